"""Train identities: the simulator announces each identified train before it reaches the
array (what a train describer does), and an endless fleet brings the same named trainsets
back with their defects, so wheel histories build up."""

from __future__ import annotations

import itertools

import pytest

from interrogator_sim import ScenarioError, SimBlock, Simulator, load_scenario
from interrogator_sim.fleet import fleet_trains
from interrogator_sim.simulator import TrainApproach
from schemas.truth import PassageTruth
from tests.sim.helpers import one_car, scenario_dict

LEAD_S = 2.0


def _stream(layout, trains, lead_s=LEAD_S):
    sim = Simulator(load_scenario(scenario_dict(trains)), layout)
    return sim, list(sim.stream(block_s=0.05, announce_lead_s=lead_s))


def test_identified_trains_are_announced_before_any_of_their_frames(layout):
    trains = [{**one_car(90), "train_id": "EMU-1", "vehicle_type": "emu"},
              {**one_car(90), "gap_before_s": 0.5},  # nobody upstream knows this one
              {**one_car(90), "gap_before_s": 4.0, "train_id": "EMU-3"}]
    sim, items = _stream(layout, trains)
    approaches = [(i, it) for i, it in enumerate(items) if isinstance(it, TrainApproach)]
    assert [a.train["train_id"] for _, a in approaches] == ["EMU-1", "EMU-3"]
    assert approaches[0][1].train == {"schema": "trackside.train/1", "train_id": "EMU-1", "wheel_diameter_m": 0.92,
                                      "axles_per_vehicle": 4, "vehicle_type": "emu"}
    assert "vehicle_type" not in approaches[1][1].train
    passages = sim._finite_passages()
    truths = [it for it in items if isinstance(it, PassageTruth)]
    for (position, approach), passage in zip(approaches, (passages[0], passages[2])):
        truth = truths[passage.index]
        # The head reaches the first grating after the train enters and before axle 1 is mid-array.
        assert passage.t_enter_s < approach.t_expected_s < truth.t_first_axle_s
        first_frame_with_train = next(i for i, it in enumerate(items) if isinstance(it, SimBlock)
                                      and it.t0_s + 0.05 > passage.t_enter_s)
        assert position < first_frame_with_train
        # Not earlier than the lead asks, when the train was scheduled in time for it.
        assert approach.t_announce_s >= approach.t_expected_s - LEAD_S - 0.05
    assert approaches[1][1].t_announce_s == pytest.approx(approaches[1][1].t_expected_s - LEAD_S, abs=0.05)


def test_without_a_lead_the_stream_has_no_announcements(layout):
    sim = Simulator(load_scenario(scenario_dict([{**one_car(90), "train_id": "EMU-1"}])), layout)
    assert not any(isinstance(it, TrainApproach) for it in sim.stream(block_s=0.05))


FLEET = {"gap_min_s": 20, "gap_max_s": 40, "speed_min_kmh": 30, "speed_max_kmh": 90,
         "first_train_defective": True, "defect_growth_per_passage": 0.05,
         "fleet": [{"train_id": "EMU-A", "consist": "emu8", "vehicle_type": "emu",
                    "wheels": {"3/left": {"flats": [{"depth_mm": 0.2}],
                                          "polygon": [{"order": 20, "level_db": 20}]}}},
                   {"train_id": "MET-B", "consist": "metro6", "direction": "-x"},
                   {"train_id": "FRT-C", "consist": "freight4_empty", "vehicles": 8}]}


def _fleet(seed: int, n: int):
    spec = load_scenario({"schema": "trackside.scenario/1", "seed": seed, "endless": FLEET}).endless
    return list(itertools.islice(fleet_trains(seed, spec), n))


def test_a_fleet_brings_its_trainsets_back_with_growing_defects():
    trains = _fleet(seed=4, n=30)
    assert trains[0].train_id == "EMU-A"  # first_train_defective
    assert {t.train_id for t in trains} == {"EMU-A", "MET-B", "FRT-C"}
    assert all(t.direction == "-x" for t in trains if t.train_id == "MET-B")
    assert all(t.vehicles == 8 for t in trains if t.train_id == "FRT-C")
    defective = [t.wheels["3/left"] for t in trains if t.train_id == "EMU-A"]
    depths = [w.flats[0].depth_mm for w in defective]
    assert depths[:3] == pytest.approx([0.2, 0.21, 0.2205])
    assert [w.polygon[0].level_db for w in defective[:2]] == pytest.approx([20.0, 20.42], abs=0.01)
    assert all(not t.wheels for t in trains if t.train_id != "EMU-A")
    assert [t.speed_kmh for t in _fleet(seed=4, n=30)] == [t.speed_kmh for t in trains]  # deterministic
    assert [t.train_id for t in _fleet(seed=5, n=30)] != [t.train_id for t in trains]


def test_fleet_errors_name_the_field():
    bad_wheel = {**FLEET, "fleet": [{"train_id": "X", "consist": "metro6", "wheels": {"99/left": {}}}]}
    with pytest.raises(ScenarioError, match=r"endless\.fleet\.0.*only 24 axles"):
        load_scenario({"schema": "trackside.scenario/1", "seed": 1, "endless": bad_wheel})
    twice = {**FLEET, "fleet": FLEET["fleet"][:1] * 2}
    with pytest.raises(ScenarioError, match="train_id must be unique"):
        load_scenario({"schema": "trackside.scenario/1", "seed": 1, "endless": twice})
