"""Wheel-flat detector: Bayesian-learned Chauvenet limits on normalised rail-foot strain.

Public API::

    from pipeline.flat import FlatParams, FlatSiteState, FlatWheelResult, detect_flats
    result, new_state = detect_flats(layout, passage, windows, params, state)
"""

from pipeline.flat.detector import FlatWheelResult, detect_flats
from pipeline.flat.params import FlatParams
from pipeline.flat.state import FlatSiteState

__all__ = ["FlatParams", "FlatSiteState", "FlatWheelResult", "detect_flats"]
