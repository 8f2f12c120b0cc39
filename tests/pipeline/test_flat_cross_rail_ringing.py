"""Another wheel's defect striking outside the array rings into the other rail only through its axle-mate."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.flat import FlatParams, detect_flats
from pipeline.flat.detector import mark_ringing

from tests.pipeline.test_flat_reach import HALF_ARRAY_M, SPEED_MPS, _judged
from tests.pipeline.test_flat_wrong_verdicts import _one_passage

DIAMETER_M = 0.92
SOURCE_PEAK_UE = 20.0


def _ringing_rejects(target_rail: str, target_peak_ue: float) -> bool:
    """Whether a hit of axle 2 left or right, 2 m behind axle 1 left's defect one revolution on, is its ringing."""
    circumference = np.pi * DIAMETER_M
    source, target = (1, "left"), (2, "left" if target_rail == "north" else "right")
    judged = {source: _judged(source, 0.0, [0.0], SOURCE_PEAK_UE, rail="north"),
              target: _judged(target, 2.0 / SPEED_MPS, [circumference / SPEED_MPS], target_peak_ue, rail=target_rail)}
    timing = {source: (0.0, SPEED_MPS), target: (2.0 / SPEED_MPS, SPEED_MPS)}
    mark_ringing(judged, {k: (circumference, circumference) for k in judged}, timing, HALF_ARRAY_M, FlatParams(),
                 {target})
    return 0 in judged[target].rejected


@pytest.mark.parametrize("target_rail, target_peak_ue, rejected", [
    ("north", 0.9 * SOURCE_PEAK_UE, True),   # same rail: ringing up to the defect's own peak
    ("south", 0.9 * SOURCE_PEAK_UE, False),  # other rail: far stronger than the axle-mate can carry
    ("south", 0.4 * SOURCE_PEAK_UE, False),
    ("south", 0.2 * SOURCE_PEAK_UE, True),   # weak enough to be the strike carried across the axle
])
def test_ringing_on_the_other_rail_is_charged_only_below_the_cross_rail_fraction(target_rail, target_peak_ue,
                                                                                   rejected):
    assert FlatParams().cross_ringing_ratio == 0.3
    assert _ringing_rejects(target_rail, target_peak_ue) == rejected


def test_a_flat_on_the_right_rail_is_kept_when_a_left_flat_strikes_outside_the_array_at_its_time(layout):
    """EMU at 60 km/h: 1/left's 0.25 mm flat strikes again one revolution on (outside the array)
    just as 2/right's flat hits under the array; the 78 ue hit on 2/right was rejected as the
    ringing of the 89 ue defect on the other rail."""
    flats = {"1/left": {"flats": [{"depth_mm": 0.25, "kind": "fresh", "position_deg": 5.0}]},
             "2/right": {"flats": [{"depth_mm": 0.25, "kind": "rounded", "position_deg": 5.0}]}}
    passage, windows = _one_passage(layout, {"consist": "emu8", "vehicles": 1, "speed_kmh": 60, "gap_before_s": 0.5,
                                             "wheels": flats}, seed=29)

    results, _ = detect_flats(layout, passage, windows, FlatParams(), None)

    assert sorted(k for k, r in results.items() if r.flat.detected) == [(1, "left"), (2, "right")]
    defect, = results[(2, "right")].flat.defects
    assert defect.depth_mm == pytest.approx(0.25, rel=0.3)
