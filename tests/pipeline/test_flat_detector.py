"""End-to-end tests of the flat detector: simulator -> segmentation -> detect_flats."""

import json

import numpy as np
import pytest

from pipeline.flat import FlatParams, FlatSiteState, detect_flats
from pipeline.segmentation import Segmenter
from schemas.messages import PassageRecord, WheelWindow

from tests.pipeline.conftest import feed_blocks, scenario, simulate


def _passages(layout, data):
    blocks, truths = simulate(data)
    events = feed_blocks(Segmenter(layout), blocks)
    windows = [e for e in events if isinstance(e, WheelWindow)]
    passages = [e for e in events if isinstance(e, PassageRecord)]
    return [(p, [w for w in windows if w.header.passage_id == p.passage_id]) for p in passages], truths


def _one_vehicle(speed_kmh, wheels=None, seed=11, faults=None):
    return scenario([{"consist": "emu8", "vehicles": 1, "speed_kmh": speed_kmh, "gap_before_s": 0.5,
                      "wheels": wheels or {}}], seed=seed, faults=faults)


def south_gratings_lost(layout, windows):
    """The windows with all but two south foot gratings lost (NaN)."""
    south = [s.id for s in layout.sensors if s.rail == "south" and s.mount == "foot"]
    broken = []
    for w in windows:
        strain = {g: a.copy() for g, a in w.strain_ue.items()}
        if w.header.rail == "south":
            cols = [i for i, sid in enumerate(w.header.groups[0].sensor_ids) if sid in south[2:]]
            strain["foot"][:, cols] = np.nan
        broken.append(WheelWindow(header=w.header, strain_ue=strain))
    return broken


FLAT_AT_40 = _one_vehicle(40, {"3/right": {"flats": [{"depth_mm": 0.2, "kind": "fresh", "position_deg": 0}]}})


@pytest.fixture(scope="module")
def flat_passage(layout):
    passages, _ = _passages(layout, FLAT_AT_40)
    assert len(passages) == 1
    return passages[0]


def test_flat_wheel_detected_and_its_axle_mate_not(layout, flat_passage):
    passage, windows = flat_passage
    results, state = detect_flats(layout, passage, windows, FlatParams(), None)
    assert len(results) == 8
    detected = sorted(k for k, r in results.items() if r.flat.detected)
    assert detected == [(3, "right")]
    flat_wheel = results[(3, "right")]
    defect = flat_wheel.flat.defects[0]
    assert 0.1 < defect.depth_mm < 0.4 and len(defect.gratings) >= 3
    # the simulator's 0.2 mm fresh flat at 40 km/h strikes with ~132 kN on a ~61 kN wheel
    assert 100 < defect.impact_kN < 170
    assert flat_wheel.peak_dynamic_load_kN == defect.impact_kN
    assert flat_wheel.dynamic_ratio == pytest.approx(defect.impact_kN / flat_wheel.static_load_kN)
    healthy = results[(1, "left")]
    assert 0.95 < healthy.dynamic_ratio < 1.1
    # the axle-mate felt the impact, and the detector says so instead of flagging it
    mate_hits = results[(3, "left")].evidence["hits"]
    assert any(h["rejected"] and "echo" in h["rejected"] for h in mate_hits)
    assert state.passages == 1 and "NF01" in state.posteriors


def test_dead_grating_is_left_out_and_named(layout, flat_passage):
    passage, windows = flat_passage
    results, _ = detect_flats(layout, passage, windows, FlatParams(), None)
    # the shared test scenario kills NF05 (north rail)
    north = [r for (a, side), r in results.items() if layout.side_rail(side, passage.direction) == "north"]
    for r in north:
        assert "NF05" not in r.flat.gratings_used and len(r.flat.gratings_used) == 20
        assert "NF05" in r.evidence["gratings_excluded"]


def test_same_input_same_output_bit_for_bit(layout, flat_passage):
    passage, windows = flat_passage
    first, state_a = detect_flats(layout, passage, windows, FlatParams(), None)
    second, state_b = detect_flats(layout, passage, list(reversed(windows)), FlatParams(), None)
    dump = lambda res: json.dumps({f"{k}": (r.flat.model_dump(), r.static_load_kN, r.evidence)
                                   for k, r in res.items()}, sort_keys=True)
    assert dump(first) == dump(second)
    assert state_a.to_json() == state_b.to_json()


def test_state_round_trips_through_json_and_carries_over(layout, flat_passage):
    passage, windows = flat_passage
    _, state = detect_flats(layout, passage, windows, FlatParams(), None)
    restored = FlatSiteState.from_json(json.loads(json.dumps(state.to_json())))
    assert restored == state
    results, later = detect_flats(layout, passage, windows, FlatParams(), restored)
    assert later.passages == 2
    assert later.posteriors["SF10"].k > state.posteriors["SF10"].k
    assert sorted(k for k, r in results.items() if r.flat.detected) == [(3, "right")]


def test_bad_state_names_the_field():
    with pytest.raises(ValueError, match="posteriors.NF01.k"):
        FlatSiteState.from_json({"site": "demo-site", "layout_id": 1,
                                 "posteriors": {"NF01": {"mu": 0, "k": -1, "alpha": 1, "beta": 1}}})


def test_params_are_json_and_validated():
    params = FlatParams()
    assert FlatParams.model_validate_json(params.model_dump_json()) == params
    with pytest.raises(ValueError, match="own_zone_m"):
        FlatParams(own_zone_m=2.0)


def test_too_few_gratings_is_insufficient_data_not_healthy(layout, flat_passage):
    passage, windows = flat_passage
    south = [s.id for s in layout.sensors if s.rail == "south" and s.mount == "foot"]
    results, _ = detect_flats(layout, passage, south_gratings_lost(layout, windows), FlatParams(), None)
    for (axle, side), r in results.items():
        if layout.side_rail(side, passage.direction) == "south":
            assert r.flat.status == "insufficient_data" and not r.flat.detected
            assert "need 3" in r.flat.reason and r.flat.gratings_used == south[:2]
        else:
            assert r.flat.status == "judged"


def test_window_of_another_passage_is_refused(layout, flat_passage):
    passage, windows = flat_passage
    other = passage.model_copy(update={"passage_id": "demo-site/elsewhere"})
    with pytest.raises(ValueError, match="belongs to passage"):
        detect_flats(layout, other, windows, FlatParams(), None)


def test_healthy_train_no_detection_and_true_static_loads(layout):
    passages, truths = _passages(layout, _one_vehicle(30, seed=23))
    assert len(passages) == 1
    passage, windows = passages[0]
    results, _ = detect_flats(layout, passage, windows, FlatParams(), None)
    assert len(results) == 8
    assert not [k for k, r in results.items() if r.flat.detected]
    true_loads = {(a.index, w.side): w.static_load_kN for a in truths[0].axles for w in a.wheels}
    for key, r in results.items():
        assert r.static_load_kN == pytest.approx(true_loads[key], rel=0.03)


def test_flat_at_108_kmh_is_charged_to_its_own_wheel_only(layout):
    # At 30 m/s the two gratings either side of the impact peak within a few per cent, and
    # the flat's strike outside the array rings under the bogie neighbour (axle 3).
    data = _one_vehicle(108, {"4/right": {"flats": [{"depth_mm": 0.261, "kind": "fresh",
                                                     "position_deg": 102.7}]}})
    passages, _ = _passages(layout, data)
    assert len(passages) == 1 and passages[0][0].axle_count == 4
    results, _ = detect_flats(layout, *passages[0], FlatParams(), None)
    assert sorted(k for k, r in results.items() if r.flat.detected) == [(4, "right")]


def test_freight_flat_striking_outside_the_array_is_not_charged_to_the_bogie_neighbour(layout):
    # The live demo's first train (freight4_empty, 70.4 km/h): axle 1's 0.84 m wheel strikes
    # again 2.64 m on, just past the array, while axle 2 of the bogie is over the gratings.
    # The window header has no diameter, so the detector must not assume a 0.92 m wheel.
    data = scenario([{"consist": "freight4_empty", "vehicles": 1, "speed_kmh": 70.4, "gap_before_s": 0.5,
                      "wheels": {"1/left": {"flats": [{"depth_mm": 0.158, "kind": "fresh",
                                                       "position_deg": 282.5}]}}}], seed=11)
    passages, truths = _passages(layout, data)
    assert len(passages) == 1 and passages[0][0].axle_count == 4
    hits_x = [h.x_m for h in truths[0].axles[0].wheels[0].flats[0].hits]
    assert any(3.45 < x < 3.8 for x in hits_x)  # the strike the neighbour's gratings ring with
    results, _ = detect_flats(layout, *passages[0], FlatParams(), None)
    assert sorted(k for k, r in results.items() if r.flat.detected) == [(1, "left")]
