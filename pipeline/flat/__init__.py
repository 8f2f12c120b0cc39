"""Wheel-flat detector: Bayesian-learned Chauvenet limits on normalised rail-foot strain.

Thesis ch. 5.1-5.2 with these changes: the repeated Savitzky-Golay high-pass is one FFT
filter whose cut-off is fixed along the rail (so slow flats survive at 10 km/h); the ideal
round-wheel response is fused per grating over the passage's wheels against wheel
position; outliers are found against the medoid of the PDF-overlap similarity matrix; the
per-grating posterior is carried between passages (:class:`FlatSiteState`); hits must lie
under their own wheel (placed by their RMS over the impact) and above the wheel's periodic
background (a polygon's force all along its path), and hits that are the axle-mate's echo,
a bogie neighbour's impact or the ringing of another wheel's defect striking outside the
array are dropped (without a header diameter its strikes are expected wherever 0.80-0.96 m
wheels put them); the depth model has a static-load term and is fitted on fresh and
rounded flats together.

Public API::

    from pipeline.flat import FlatParams, FlatPassage, FlatSiteState, FlatWheelResult, detect_flats
    result, new_state = detect_flats(layout, passage, windows, params, state)
    # streaming, early verdicts per axle (the same code path):
    flats = FlatPassage(layout, started, params, state)
    released = flats.add_window(window)        # or flats.add_progress(progress)
    result, new_state = flats.finish(passage)

Modules: :mod:`.smoothing` (H^m high-pass), :mod:`.wheel` (timing, residual, static load),
:mod:`.normalise` (ideal response), :mod:`.posterior` (NIG), :mod:`.proximity` (outliers),
:mod:`.chauvenet` (limits, masks), :mod:`.confirmation` (hits, revolutions),
:mod:`.background` (a polygon's periodic anomaly level), :mod:`.opposite` (echoes),
:mod:`.estimates` (depth, length, force), :mod:`.detector` (the steps),
:mod:`.passage` (their order, the release rule for early verdicts), :mod:`.state` (what a site learns),
:mod:`.stacking` (how many wheels one stacked pass takes).
"""

from pipeline.flat.detector import FlatWheelResult
from pipeline.flat.params import FlatParams
from pipeline.flat.passage import FlatPassage, context_distance_m, detect_flats
from pipeline.flat.state import FlatSiteState

__all__ = ["FlatParams", "FlatPassage", "FlatSiteState", "FlatWheelResult", "context_distance_m", "detect_flats"]
