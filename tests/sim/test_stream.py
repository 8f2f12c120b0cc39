"""Stream contract, determinism, recordings, scenarios and faults."""

from __future__ import annotations

import csv
import itertools
import json
from importlib import resources

import numpy as np
import pytest

from tests.sim.helpers import QUIET_READOUT, one_car, run, scenario_dict
from interrogator_sim import ScenarioError, SimBlock, Simulator, load_scenario, write_recording
from interrogator_sim.thesis import TEST1_DEFECTS, thesis_test1_scenario, thesis_test2_scenario
from interrogator_sim.readout import Readout
from interrogator_sim.scenario import FaultSpec, ReadoutSpec
from interrogator_sim.thesis import main as thesis_main
from schemas.truth import PassageTruth


def test_blocks_cover_the_same_spans_foot_then_web(layout):
    sim = Simulator(load_scenario(scenario_dict([one_car(60)])), layout)
    items = list(sim.stream(block_s=0.02))
    blocks = [b for b in items if isinstance(b, SimBlock)]
    foot, web = blocks[0::2], blocks[1::2]
    assert [b.group for b in foot] == ["foot"] * len(foot)
    assert [b.group for b in web] == ["web"] * len(web)
    for i, (f, w) in enumerate(zip(foot, web)):
        assert f.first_sample_index == 100 * i and w.first_sample_index == 20 * i
        assert f.t0_s == f.first_sample_index / 5000 and w.t0_s == w.first_sample_index / 1000
        assert f.wavelengths_nm.shape == (100, len(layout.sensors_in("foot")))
        assert w.wavelengths_nm.shape == (20, len(layout.sensors_in("web")))
    assert foot[-1].t0_s + 0.02 >= sim.end_time_s()
    truth_at = [i for i, it in enumerate(items) if isinstance(it, PassageTruth)]
    assert len(truth_at) == 1
    before = blocks[:truth_at[0]][-1]  # truth comes right after the span where t_leave + 1 s falls
    passage = next(sim.passages())
    assert before.t0_s <= passage.t_truth_s <= before.t0_s + 0.02 + 1e-9


def test_values_are_quantised_to_a_hundredth_of_a_picometre():
    data, _, _ = run(scenario_dict([one_car(40)]))
    wl = data["foot"][1]
    assert np.array_equal(wl, np.round(wl * 1e5) / 1e5)


def test_same_seed_same_bytes_and_block_size_does_not_matter(tmp_path, layout):
    flat = {"2/left": {"flats": [{"depth_mm": 0.25, "kind": "rounded", "position_deg": 90}]}}
    data = scenario_dict([one_car(40, flat)], faults={"lost_peak_fraction": 0.01})
    a = write_recording(load_scenario(data), layout, tmp_path / "a")
    b = write_recording(load_scenario(data), layout, tmp_path / "b", block_s=0.01)
    for name in ("layout.json", "foot.csv", "web.csv", "truth.json"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    other = write_recording(load_scenario({**data, "seed": 6}), layout, tmp_path / "c")
    assert (other / "foot.csv").read_bytes() != (a / "foot.csv").read_bytes()


def test_output_does_not_depend_on_how_the_stream_is_cut():
    wheels = {"2/left": {"flats": [{"depth_mm": 0.25, "kind": "rounded", "position_deg": 90}]},
              "3/right": {"polygon": [{"order": 20, "level_db": 25}]}}
    fine, _, _ = run(scenario_dict([one_car(40, wheels)]), block_s=0.01)
    coarse, _, _ = run(scenario_dict([one_car(40, wheels)]), block_s=0.3)  # 0.9 s compute chunks
    for group in ("foot", "web"):
        n = len(fine[group][1])
        assert np.array_equal(fine[group][1], coarse[group][1][:n], equal_nan=True)


def test_recording_follows_the_interchange_contract(tmp_path, layout):
    data = scenario_dict([{**one_car(40), "train_id": "EMU-7"}], faults={"lost_peak_fraction": 0.02})
    out = write_recording(load_scenario(data), layout, tmp_path / "rec")
    assert json.loads((out / "layout.json").read_text())["schema"] == "trackside.layout/1"
    assert json.loads((out / "train.json").read_text()) == {
        "schema": "trackside.train/1", "train_id": "EMU-7", "wheel_diameter_m": 0.92,
        "axles_per_vehicle": 4}
    truths = [PassageTruth.model_validate(t) for t in json.loads((out / "truth.json").read_text())]
    assert len(truths) == 1 and len(truths[0].axles) == 4
    with (out / "foot.csv").open() as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["t_s"] + [s.id for s in layout.sensors_in("foot")]
    t = np.array([float(r[0]) for r in rows[1:]])
    assert np.all(np.diff(t) > 0) and t[1] - t[0] == pytest.approx(2e-4)
    cells = [c for r in rows[1:] for c in r[1:]]
    empty = sum(c == "" for c in cells) / len(cells)
    assert 0.01 < empty < 0.03
    assert all(len(c.split(".")[1]) == 5 for c in cells[:200] if c)


def test_endless_scenario_streams_without_end_and_is_refused_by_the_writer(tmp_path, layout):
    demo = load_scenario(resources.files("interrogator_sim") / "scenarios" / "demo.json")
    sim = Simulator(demo, layout)
    assert sim.end_time_s() is None
    trains = list(itertools.islice(sim.passages(), 50))
    gaps = [b.t_enter_s - a.t_exit_s for a, b in zip(trains, trains[1:])]
    assert all(20 <= g <= 60 for g in gaps)
    assert len({t.spec.consist for t in trains}) >= 3
    assert any(w.defective for t in trains for a in t.truth.axles for w in a.wheels)
    first = list(itertools.islice(sim.stream(block_s=0.1), 40))
    assert [b.first_sample_index for b in first if b.group == "foot"] == [500 * i for i in range(20)]
    with pytest.raises(ScenarioError, match="endless"):
        write_recording(demo, layout, tmp_path / "x")


def test_shipped_scenarios_load(layout):
    folder = resources.files("interrogator_sim") / "scenarios"
    e2e = load_scenario(folder / "e2e_single_flat.json")
    wheels = e2e.trains[0].wheels
    assert list(wheels) == ["3/right"] and wheels["3/right"].flats[0].depth_mm == 0.2
    sim = Simulator(e2e, layout)
    assert sim.end_time_s() < 15  # short enough for an end-to-end test


def test_thesis_builders():
    s = thesis_test1_scenario(30, run=2)
    assert s.trains[0].speed_kmh == 30 and set(s.trains[0].wheels) == set(TEST1_DEFECTS)
    assert [f.depth_mm for f in s.trains[0].wheels["27/left"].flats] == [0.207, 0.294, 0.125, 0.057]
    assert thesis_test1_scenario(30, run=3).seed != s.seed
    assert thesis_test1_scenario(30, run=3).trains[0].wheels == s.trains[0].wheels
    p = thesis_test2_scenario(0, background=False)
    assert 19 <= p.trains[0].speed_kmh <= 22
    assert {k: w.polygon[0].level_db for k, w in p.trains[0].wheels.items()} == {
        "9/right": 18.0, "10/right": 26.0, "12/right": 20.0}
    with_background = thesis_test2_scenario(0)
    assert len(with_background.trains[0].wheels) == 64
    order20 = {k: [q.level_db for q in w.polygon if q.order == 20][0]
               for k, w in with_background.trains[0].wheels.items()}
    assert order20["10/right"] == 26.0 and max(v for k, v in order20.items()
                                               if k not in ("9/right", "10/right", "12/right")) <= 8


def test_thesis_cli_writes_one_folder_per_run(tmp_path):
    assert thesis_main(["test1", str(tmp_path), "--speeds", "50", "--runs", "1"]) == 0
    folder = tmp_path / "thesis_test1_50kmh_run1"
    truths = json.loads((folder / "truth.json").read_text())
    defective = {(a["index"], w["side"]) for a in truths[0]["axles"] for w in a["wheels"]
                 if w["defective"]}
    assert defective == {(1, "right"), (6, "right"), (24, "right"), (27, "left")}
    assert json.loads((folder / "train.json").read_text())["train_id"] == "EMU-T1-50-1"


def test_speed_profile_down_to_standstill_and_back(layout):
    train = {"consist": "emu8", "vehicles": 1, "gap_before_s": 0.0,
             "speed_profile": [[0, 36], [1.2, 0], [2.2, 0], [3.2, 36]]}
    data, truths, _ = run(scenario_dict([train], readout=QUIET_READOUT))
    axles = truths[0].axles
    assert all(np.diff([a.t_s for a in axles]) > 0)
    assert axles[0].speed_kmh < 36 and axles[-1].speed_kmh == pytest.approx(36)


@pytest.mark.parametrize("patch, field", [
    ({"speed_kmh": -10}, "trains.0.speed_kmh"),
    ({"consist": "tgv_duplex"}, "trains.0.consist"),
    ({"wheels": {"1/left": {"flats": [{"depth_mm": 5.0}]}}}, "trains.0.wheels.1/left.flats.0.depth_mm"),
    ({"wheels": {"1/left": {"flats": [{"depth_mm": 0.2, "length_mm": 80}]}}}, "length_mm"),
    ({"wheels": {"9/left": {"flats": [{"depth_mm": 0.2}]}}}, "only 4 axles"),
    ({"wheels": {"1/left": {"flats": [{"depth_mm": 0.2, "position_deg": 10},
                                      {"depth_mm": 0.2, "position_deg": 11}]}}}, "overlap"),
    ({"speed_profile": [[0, 30], [5, 0]], "speed_kmh": None}, "last speed"),
])
def test_invalid_scenarios_are_refused_naming_the_field(patch, field):
    train = {**one_car(30), **patch}
    with pytest.raises(ScenarioError, match=field.replace(".", r"\.")):
        load_scenario(scenario_dict([{k: v for k, v in train.items() if v is not None}]))


def test_unknown_fault_sensor_is_refused(layout):
    with pytest.raises(ScenarioError, match=r"faults\.dead_sensors\.0.*XX9"):
        Simulator(load_scenario(scenario_dict([one_car(30)], faults={"dead_sensors": ["XX9"]})),
                  layout)


def test_faults_dead_stuck_lost_spikes_drops_jitter(layout):
    faults = {"dead_sensors": ["NF03"], "stuck_sensors": ["SF10"], "lost_peak_fraction": 0.01,
              "spikes_per_s": 2.0, "spike_pm": 80.0, "dropped_batches_per_min": 20,
              "dropped_batch_s": 0.05}
    data, _, _ = run(scenario_dict([one_car(40)], faults=faults))
    t, wl = data["foot"]
    ids = [s.id for s in layout.sensors_in("foot")]
    assert np.isnan(wl[:, ids.index("NF03")]).all()
    stuck = wl[:, ids.index("SF10")]
    assert np.nanmax(stuck) == np.nanmin(stuck)
    other = wl[:, [i for i, s in enumerate(ids) if s not in ("NF03", "SF10")]]
    assert 0.005 < np.isnan(other).mean() < 0.015
    gaps = np.diff(t)
    assert gaps.max() >= 0.05 - 1e-9 and np.isclose(gaps.min(), 2e-4)
    t_web = data["web"][0]
    assert np.diff(t_web).max() >= 0.049
    jitter = scenario_dict([one_car(40)], faults={"clock_jitter_s": 2e-5})
    sim = Simulator(load_scenario(jitter), layout)
    first = [b for b in itertools.islice(sim.stream(), 20) if b.group == "foot"]
    offsets = [b.t0_s - b.first_sample_index / 5000 for b in first]
    assert 0 < np.std(offsets) < 1e-4


def test_readout_noise_offsets_and_slow_drift(layout):
    data, _, _ = run(scenario_dict([one_car(40)]))
    t, wl = data["foot"]
    quiet = wl[t < 0.5]  # before the train
    noise_pm = np.diff(quiet, axis=0).std(0) / np.sqrt(2) * 1000
    assert np.allclose(noise_pm, 0.5, rtol=0.15)
    lambda0 = np.array([s.lambda0_nm for s in layout.sensors_in("foot")])
    offsets_pm = (quiet.mean(0) - lambda0) * 1000
    assert np.abs(offsets_pm).max() < 30 + 25 + 1 and offsets_pm.std() > 5  # offsets + drift
    sensors = layout.sensors_in("foot")
    readout = Readout(5, 0, 5000.0, lambda0, np.ones(len(sensors)), [s.id for s in sensors],
                      ReadoutSpec(), FaultSpec())
    drift = readout.drift_pm(np.arange(0.0, 1200.0, 1.0))
    swing = np.ptp(drift, axis=0)
    assert 10 < swing.min() and swing.max() < 60  # tens of pm over minutes
    assert np.abs(np.diff(drift, axis=0)).max() < 1.0  # slow: under 1 pm per second
