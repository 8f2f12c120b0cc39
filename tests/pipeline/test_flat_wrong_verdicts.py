"""Regression tests of three wrong verdicts (issue 5): each scenario gave the wrong verdict
before its fix.

1. A strong order-20 polygon (the demo's MET-0612 7/right) was read as a 0.06 mm flat: its
   periodic force is anomalous all along the wheel's path; a flat on a polygonal wheel must
   still be found.
2. At 105 km/h a flat's hit was placed on a grating 0.42 m from its wheel (the rail's
   kHz ringing crest caught by the 5 kHz samples there), rejected, and its strikes charged
   to the bogie neighbour.
3. A 0.3 mm flat's impacts ringing into the gratings of its bogie neighbour on the same rail
   were read there as a polygon ("order 4 at 20.6 dB", watch) (bench/events_latency.py).
"""

import warnings

import pytest

from pipeline.detect import DetectorConfig, detect_passage, masked_by_flats
from pipeline.flat import FlatParams, detect_flats
from pipeline.segmentation import Segmenter
from schemas.messages import FlatDefect, FlatResult, PassageRecord, PolygonResult, WheelWindow

from tests.pipeline.conftest import feed_blocks, scenario, simulate


def _one_passage(layout, train: dict, seed: int = 11):
    blocks, truths = simulate(scenario([train], seed=seed, faults={}))
    events = feed_blocks(Segmenter(layout), blocks)
    passages = [e for e in events if isinstance(e, PassageRecord)]
    assert len(passages) == 1
    return passages[0], [e for e in events if isinstance(e, WheelWindow)]


def _flat_wheels(layout, train: dict) -> dict:
    passage, windows = _one_passage(layout, train)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        results, _ = detect_flats(layout, passage, windows, FlatParams(), None)
    return {k: r for k, r in results.items() if r.flat.detected}


def _metro(wheel: dict) -> dict:
    return {"consist": "metro6", "vehicles": 2, "speed_kmh": 40, "gap_before_s": 0.5, "wheels": {"7/right": wheel}}


STRONG_POLYGON = {"order": 20, "level_db": 26, "phase_deg": 0}
MODERATE_POLYGON = {"order": 20, "level_db": 18, "phase_deg": 0}
FLAT_015 = {"depth_mm": 0.15, "kind": "fresh", "position_deg": 90}


def test_a_strong_polygon_alone_is_not_a_flat(layout):
    assert _flat_wheels(layout, _metro({"polygon": [STRONG_POLYGON]})) == {}


def test_a_flat_on_a_polygonal_wheel_is_still_found(layout):
    found = _flat_wheels(layout, _metro({"polygon": [MODERATE_POLYGON], "flats": [FLAT_015]}))
    assert list(found) == [(7, "right")]
    assert [d.depth_mm for d in found[(7, "right")].flat.defects] == [pytest.approx(0.15, rel=0.3)]


def test_a_flat_at_105_kmh_is_placed_under_its_own_wheel(layout):
    train = {"consist": "freight4_loaded", "vehicles": 2, "speed_kmh": 104.6, "direction": "-x",
             "gap_before_s": 0.5,
             "wheels": {"8/left": {"flats": [{"depth_mm": 0.337, "kind": "fresh", "position_deg": 314.6}]}}}
    found = _flat_wheels(layout, train)
    assert list(found) == [(8, "left")]


def test_a_flat_is_not_read_as_a_polygon_on_its_bogie_neighbour(layout):
    flat = {"flats": [{"depth_mm": 0.3, "kind": "fresh", "position_deg": 0}]}
    train = {"consist": "emu8", "vehicles": 2, "speed_kmh": 40, "direction": "+x", "gap_before_s": 2.0,
             "wheels": {"8/left": flat, "4/right": flat}}
    passage, windows = _one_passage(layout, train)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        result = detect_passage(layout, passage, windows, DetectorConfig(), None, "test")
    alarmed = sorted((v.axle_index, v.side) for v in result.verdicts if v.alarm != "none")
    assert alarmed == [(4, "right"), (8, "left")]
    neighbour = next(v for v in result.verdicts if (v.axle_index, v.side) == (3, "right"))
    assert neighbour.polygon.status == "insufficient_data" and "axle 4 right" in neighbour.polygon.reason


def test_only_same_rail_wheels_within_reach_of_a_flat_are_masked():
    flat = FlatResult(detected=True, defects=[FlatDefect(t_hit_s=1.0, depth_mm=0.3)])
    polygon = PolygonResult(detected=True, order=4, level_db=20.6)
    flats = {(a, s): flat if (a, s) == (4, "right") else FlatResult(detected=False)
             for a in (1, 3, 4, 5) for s in ("left", "right")}
    polygons = {k: polygon for k in flats}
    # 10 m/s: axles 3 and 5 are 2.5 m from axle 4, axle 1 is 14 m away
    timing = {1: (0.0, 10.0), 3: (1.15, 10.0), 4: (1.4, 10.0), 5: (1.65, 10.0)}
    out = masked_by_flats(polygons, flats, timing, reach_m=2.6)
    masked = sorted(k for k, p in out.items() if p.status == "insufficient_data")
    assert masked == [(3, "right"), (4, "left"), (5, "right")]
    assert "2.5 m away" in out[(3, "right")].reason
    assert out[(4, "right")] == polygon, "the flat wheel keeps its own polygon verdict"
    assert masked_by_flats(polygons, flats, timing, reach_m=2.4)[(3, "right")] == polygon
