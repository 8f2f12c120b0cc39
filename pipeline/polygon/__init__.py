"""Polygonal-wheel detector (thesis section 5.3): per-order polygonisation index on the
rosette, web-vertical and rail-base layouts, judged against the train and the site.

Public API::

    result, new_state = detect_polygons(layout, passage, windows, PolygonParams(), state, train=None)
"""

from pipeline.polygon.detector import PolygonWheelResult, detect_polygons
from pipeline.polygon.params import PolygonParams
from pipeline.polygon.state import PolygonSiteState

__all__ = ["PolygonParams", "PolygonSiteState", "PolygonWheelResult", "detect_polygons"]
