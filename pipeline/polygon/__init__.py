"""Polygonal-wheel detector (thesis section 5.3): the wheel's dynamic force rebuilt from all
foot gratings, its per-order PI turned into a roughness level (dB re 1 um) and judged
against the train and the site; the thesis PI of the rosette, web-vertical and rail-base
layouts goes with each verdict as evidence.

Public API::

    result, new_state = detect_polygons(layout, passage, windows, PolygonParams(), state, train=None)
"""

from pipeline.polygon.detector import PolygonWheelResult, detect_polygons
from pipeline.polygon.params import PolygonParams
from pipeline.polygon.state import PolygonSiteState

__all__ = ["PolygonParams", "PolygonSiteState", "PolygonWheelResult", "detect_polygons"]
