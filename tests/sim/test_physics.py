"""Rail strain physics: influence lines, flat impacts, polygon force lines."""

from __future__ import annotations

import numpy as np
import pytest

from tests.sim.helpers import QUIET_READOUT, one_car, run, scenario_dict
from interrogator_sim import Simulator, load_scenario
from interrogator_sim.influence import influence_table
from interrogator_sim.scenario import flat_length_mm
from interrogator_sim.track import CURVATURE_NODES, IMPULSE_DT_S, impulse_responses
from interrogator_sim.wheel_rail import (FlatStrike, flat_impacts, polygon_amplitude_um,
                                         polygon_level_db)

NOISE_PM = 0.5


def _foot_rows(layout, rail):
    return [i for i, s in enumerate(layout.sensors_in("foot")) if s.rail == rail]


def test_round_wheel_foot_peak_and_valley(layout):
    """63.8 kN: peak 113-139 ue from sleeper to mid-span, valley -26..-30 ue at ~1.15 m."""
    sensors = layout.sensors_in("foot")
    table = influence_table(layout, sensors)
    x = table.x0_m + table.dx_m * np.arange(table.ue_per_kn.shape[1])
    by_id = {s.id: i for i, s in enumerate(sensors)}
    over_sleeper = table.ue_per_kn[by_id["NF09"]] * 63.8   # x = 1.2 m, a sleeper
    mid_span = table.ue_per_kn[by_id["NF11"]] * 63.8       # x = 1.5 m
    assert 110 <= over_sleeper.max() <= 117
    assert 135 <= mid_span.max() <= 142
    for line, x_s in ((over_sleeper, 1.2), (mid_span, 1.5)):
        valley = np.argmin(line)
        assert -31 <= line[valley] <= -25
        assert 1.0 <= abs(x[valley] - x_s) <= 1.25


def test_web_gauges_follow_their_mount(layout):
    sensors = layout.sensors_in("web")
    table = influence_table(layout, sensors)
    x = table.x0_m + table.dx_m * np.arange(table.ue_per_kn.shape[1])
    for s, line in zip(sensors, table.ue_per_kn):
        if s.mount == "web_vertical":
            assert line.max() <= 0 and abs(x[np.argmin(line)] - s.x_m) < 0.01
        else:
            before, after = line[x < s.x_m - 0.05], line[x > s.x_m + 0.05]
            # The shear changes sign as the load passes the section; +-45 deg are opposite.
            assert np.sign(before[np.argmax(abs(before))]) == -np.sign(after[np.argmax(abs(after))])
            # Convention: with the load on the -x side of the section the shear force is
            # negative, so the +45 deg gauge is in compression.
            assert np.sign(before[np.argmax(abs(before))]) == -np.sign(s.angle_deg)


def test_simulated_peak_matches_static_load(layout):
    """At low speed and without noise, the first axle's foot peak over a sleeper is ~113 ue."""
    data, truths, _ = run(scenario_dict([one_car(10)], readout=QUIET_READOUT))
    t, wl = data["foot"]
    strain = (wl - wl[0]) * 1000
    i = [s.id for s in layout.sensors_in("foot")].index("NF09")
    first_peak = strain[np.abs(t - truths[0].axles[0].t_s) < 0.5, i].max()
    assert 110 <= first_peak <= 118


@pytest.mark.parametrize("speed_kmh", [30, 50])
def test_each_flat_hit_is_seen_by_three_adjacent_foot_gratings(layout, speed_kmh):
    flat = {"3/right": {"flats": [{"depth_mm": 0.2, "kind": "fresh", "position_deg": 40}]}}
    healthy, _, _ = run(scenario_dict([one_car(speed_kmh)]))
    flawed, truths, _ = run(scenario_dict([one_car(speed_kmh, flat)]))
    t, wl = flawed["foot"]
    diff_ue = (wl - healthy["foot"][1]) * 1000  # same seed: identical noise, drift, offsets
    wheel = truths[0].axles[2].wheels[1]
    assert wheel.side == "right" and wheel.rail == layout.side_rail("right", "+x")
    rows = _foot_rows(layout, wheel.rail)
    hits_inside = [h for h in wheel.flats[0].hits if 0.0 <= h.x_m <= 3.0]
    assert hits_inside
    for hit in hits_inside:
        near = np.abs(t - hit.t_s) < 0.01
        seen = np.abs(diff_ue[near][:, rows]).max(0) > 3 * NOISE_PM
        runs = np.diff(np.concatenate([[0], seen.astype(int), [0]]))
        longest = (np.flatnonzero(runs == -1) - np.flatnonzero(runs == 1)).max()
        assert longest >= 3, f"hit at x={hit.x_m:.2f} m seen by only {longest} adjacent FBGs"
        # The truth names the gratings that see the hit: those where the signal shows it.
        foot_ids = [s.id for s in layout.sensors_in("foot")]
        named = {foot_ids[i] for i in rows if foot_ids[i] in hit.seen_by}
        assert named >= {foot_ids[rows[j]] for j in np.flatnonzero(seen)}


def test_one_hit_per_revolution_at_50kmh(layout):
    flat = {"1/left": {"flats": [{"depth_mm": 0.3, "kind": "fresh", "position_deg": 0}]}}
    healthy, _, _ = run(scenario_dict([one_car(50)]))
    flawed, truths, _ = run(scenario_dict([one_car(50, flat)]))
    hits = truths[0].axles[0].wheels[0].flats[0].hits
    period = np.diff([h.t_s for h in hits])
    assert np.allclose(period, np.pi * 0.92 / (50 / 3.6), atol=1e-4)
    assert abs(period[0] - 0.208) < 0.001
    # The signal itself shows one impact per revolution, at the truth times.
    t, wl = flawed["foot"]
    rows = _foot_rows(layout, "north")
    energy = (((wl - healthy["foot"][1]) * 1000)[:, rows] ** 2).sum(1)
    for h in hits:
        if 0 <= h.x_m <= 3:
            window = np.abs(t - h.t_s) < 0.05
            assert abs(t[window][np.argmax(energy[window])] - h.t_s) < 0.004


def test_flat_impact_force_grows_with_speed_and_depth():
    """Model B: deeper flats and higher speeds hit harder; contact is lost only when severe."""
    forces = {}
    for depth in (0.062, 0.353):
        for kmh in (10, 50):
            _, truths, _ = run(scenario_dict([one_car(kmh, {"1/left": {"flats": [
                {"depth_mm": depth, "kind": "fresh", "position_deg": 0}]}})], readout=QUIET_READOUT))
            hit = truths[0].axles[0].wheels[0].flats[0].hits[0]
            forces[depth, kmh] = hit
    assert forces[0.353, 50].peak_force_kN > forces[0.353, 10].peak_force_kN > 63.8
    assert forces[0.353, 50].peak_force_kN > forces[0.062, 50].peak_force_kN
    assert forces[0.353, 50].contact_loss and not forces[0.062, 10].contact_loss


def test_opposite_wheel_feels_a_fraction_of_the_impact(layout):
    flat = {"1/left": {"flats": [{"depth_mm": 0.3, "kind": "fresh", "position_deg": 0}]}}
    healthy, _, _ = run(scenario_dict([one_car(40)], readout=QUIET_READOUT))
    flawed, truths, _ = run(scenario_dict([one_car(40, flat)], readout=QUIET_READOUT))
    hit = truths[0].axles[0].wheels[0].flats[0].hits[1]  # the one at the array middle
    t, wl = flawed["foot"]
    diff = np.abs((wl - healthy["foot"][1]) * 1000)[np.abs(t - hit.t_s) < 0.01]
    own = diff[:, _foot_rows(layout, "north")].max()
    other = diff[:, _foot_rows(layout, "south")].max()
    assert 0.15 < other / own < 0.45


def test_polygon_line_at_h_v_over_pi_d(layout):
    """The wheel-rail force of an order-20 polygon has its line at h v / (pi D)."""
    data = scenario_dict([one_car(20, {"1/right": {"polygon": [
        {"order": 20, "level_db": 26, "phase_deg": 0}]}})])
    _, _, sim = run(data, block_s=0.1)
    train = next(sim.passages())
    t = np.arange(0, 2.0, 1e-3) + train.truth.t_first_axle_s - 1.0
    force = train.wheel_force_kn(t, train.distance_m(t))[0, 1]
    spectrum = np.abs(np.fft.rfft((force - force.mean()) * np.hanning(len(t))))
    freq = np.fft.rfftfreq(len(t), 1e-3)
    expected = 20 * (20 / 3.6) / (np.pi * 0.92)
    assert abs(freq[np.argmax(spectrum)] - expected) <= 0.5


def test_polygon_force_grows_with_speed_below_p2():
    amplitudes = []
    for kmh in (15, 25):
        _, _, sim = run(scenario_dict([one_car(kmh, {"1/right": {"polygon": [
            {"order": 20, "level_db": 20}]}})]), block_s=0.1)
        train = next(sim.passages())
        t = train.truth.t_first_axle_s + np.arange(0, 1.0, 1e-3)
        force = train.wheel_force_kn(t, train.distance_m(t))[0, 1]
        amplitudes.append(np.ptp(force) / 2)
    assert amplitudes[1] > 1.5 * amplitudes[0]


def test_polygon_db_amplitude_round_trip():
    assert polygon_amplitude_um(20.0) == pytest.approx(14.142, abs=1e-3)
    assert polygon_amplitude_um(0.0) == pytest.approx(np.sqrt(2))
    for level in (-5.0, 0.0, 18.0, 26.0, 40.0):
        assert polygon_level_db(polygon_amplitude_um(level)) == pytest.approx(level, abs=1e-12)


def test_passage_truth_times_match_the_strain_peaks(layout):
    data, truths, _ = run(scenario_dict([one_car(30)], readout=QUIET_READOUT))
    t, wl = data["foot"]
    i = [s.id for s in layout.sensors_in("foot")].index("NF11")  # x = 1.5 m, array middle
    strain = (wl[:, i] - wl[0, i]) * 1000
    first = truths[0].axles[0]
    window = np.abs(t - first.t_s) < 0.1
    assert abs(t[window][np.argmax(strain[window])] - first.t_s) < 0.002
    assert first.speed_kmh == pytest.approx(30)


def test_direction_minus_x_reverses_order_and_rails(layout):
    data, truths, _ = run(scenario_dict([one_car(30, direction="-x")], readout=QUIET_READOUT))
    t, wl = data["foot"]
    ids = [s.id for s in layout.sensors_in("foot")]
    strain = (wl - wl[0]) * 1000
    t_at_0 = t[np.argmax(strain[:, ids.index("NF01")] > 50)]  # first arrival of a wheel
    t_at_3 = t[np.argmax(strain[:, ids.index("NF21")] > 50)]
    assert t_at_0 - t_at_3 == pytest.approx(3.0 / (30 / 3.6), abs=0.01)
    assert truths[0].axles[0].wheels[0].rail == layout.side_rail("left", "-x") == "south"


@pytest.mark.parametrize("speed_kmh, depth_mm", [(30, 0.2), (40, 0.3), (50, 0.35)])
def test_impact_strain_decays_away_from_the_hit_as_published(layout, speed_kmh, depth_mm):
    """Seed notes (Model B FE prototype): the foot grating 0.15 m from a fresh-flat impact sees
    60-70 % of the at-impact strain change, the one over the sleeper 0.3 m away 30-45 %."""
    flat = {"1/left": {"flats": [{"depth_mm": depth_mm, "kind": "fresh", "position_deg": 0}]}}
    healthy, _, _ = run(scenario_dict([one_car(speed_kmh)], readout=QUIET_READOUT))
    flawed, truths, _ = run(scenario_dict([one_car(speed_kmh, flat)], readout=QUIET_READOUT))
    hit = truths[0].axles[0].wheels[0].flats[0].hits[1]
    assert hit.x_m == pytest.approx(1.5)  # position 0 deg: at the array middle, mid-span
    t, wl = flawed["foot"]
    change = np.abs((wl - healthy["foot"][1]) * 1000)[np.abs(t - hit.t_s) < 0.03].max(0)
    ids = [s.id for s in layout.sensors_in("foot")]
    at_hit = change[ids.index("NF11")]
    for next_to, over_sleeper in (("NF10", "NF09"), ("NF12", "NF13")):
        assert 0.55 <= change[ids.index(next_to)] / at_hit <= 0.75
        assert 0.30 <= change[ids.index(over_sleeper)] / at_hit <= 0.50


def test_impact_at_50kmh_matches_the_model_b_prototype(layout):
    """Fresh 0.353 mm at 50 km/h: the notes' FE prototype gives -125/+100 ue at the impact gauge."""
    flat = {"1/left": {"flats": [{"depth_mm": 0.353, "kind": "fresh", "position_deg": 0}]}}
    healthy, _, _ = run(scenario_dict([one_car(50)], readout=QUIET_READOUT))
    flawed, truths, _ = run(scenario_dict([one_car(50, flat)], readout=QUIET_READOUT))
    hit = truths[0].axles[0].wheels[0].flats[0].hits[1]
    t, wl = flawed["foot"]
    at_hit = ((wl - healthy["foot"][1]) * 1000)[np.abs(t - hit.t_s) < 0.03,
                                                [s.id for s in layout.sensors_in("foot")].index("NF11")]
    assert -150 < at_hit.min() < -95 and 70 < at_hit.max() < 120
    assert hit.peak_force_kN == pytest.approx(176, abs=5) and hit.contact_loss


def test_rail_ringing_after_an_impulse_dies_out(layout):
    """15 ms after a unit impulse the curvature under the load is below 0.5 % of its peak
    wherever the load stands in the bay (pads and the rail's own loss damp the waves)."""
    dynamics = impulse_responses(tuple(layout.sleepers_x_m))
    under_load = dynamics.curvature[:, CURVATURE_NODES]  # (n_offsets, n_steps)
    late = under_load[:, int(0.015 / IMPULSE_DT_S):]
    assert (np.abs(late).max(1) < 0.005 * np.abs(under_load).max(1)).all()


def test_worn_wheel_hits_once_per_its_own_revolution():
    wheels = {"1/left": {"diameter_m": 0.86, "static_load_kN": 80.0,
                         "flats": [{"depth_mm": 0.2, "kind": "fresh", "position_deg": 0}]}}
    _, truths, _ = run(scenario_dict([one_car(50, wheels)], readout=QUIET_READOUT))
    wheel = truths[0].axles[0].wheels[0]
    assert wheel.diameter_m == 0.86 and wheel.static_load_kN == 80.0
    assert truths[0].axles[0].wheels[1].diameter_m == 0.92
    period = np.diff([h.t_s for h in wheel.flats[0].hits])
    assert np.allclose(period, np.pi * 0.86 / (50 / 3.6), atol=1e-4)
    assert wheel.flats[0].length_mm == pytest.approx(np.sqrt(8 * 430 * 0.2))


def test_healthy_wheels_carry_low_order_out_of_roundness(layout):
    """Every wheel without a scenario polygon gets orders 1-3 at 10-20 dB re 1 um (healthy
    background), the same on every run of the scenario; a scenario polygon replaces it."""
    data = scenario_dict([one_car(50, {"2/left": {"polygon": [{"order": 20, "level_db": 22}]}})])
    train = next(Simulator(load_scenario(data), layout).passages())
    again = next(Simulator(load_scenario(data), layout).passages())
    assert train.truth == again.truth
    wheels = {(a.index, w.side): w for a in train.truth.axles for w in a.wheels}
    polygonal = wheels.pop((2, "left"))
    assert [(p.order, p.level_db) for p in polygonal.polygon] == [(20, 22.0)] and polygonal.defective
    for w in wheels.values():
        assert [p.order for p in w.polygon] == [1, 2, 3] and not w.defective
        assert all(10 <= p.level_db <= 20 for p in w.polygon)
    assert len({tuple(p.level_db for p in w.polygon) for w in wheels.values()}) == len(wheels)
    # The out-of-roundness reaches the wheel-rail force as exactly its three harmonics.
    t = train.truth.t_first_axle_s + np.arange(0, 2.0, 1e-3)
    deviation = train.wheel_force_kn(t, train.distance_m(t))[0, 0] - train.loads_kn[0, 0]
    omega = 2 * np.pi * np.array([1, 2, 3]) * (50 / 3.6) / (np.pi * 0.92)
    basis = np.hstack([np.cos(np.outer(t, omega)), np.sin(np.outer(t, omega))])
    residual = deviation - basis @ np.linalg.lstsq(basis, deviation, rcond=None)[0]
    assert np.abs(deviation).max() > 0 and np.abs(residual).max() < 1e-6 * np.abs(deviation).max()


@pytest.mark.parametrize("kind, depth_mm, speed_kmh, p_min_kn, p_max_kn", [
    ("fresh", 0.062, 10, 56, 72), ("fresh", 0.195, 30, 27, 114), ("fresh", 0.353, 50, 0, 176),
    ("rounded", 0.062, 50, 42, 91), ("rounded", 0.353, 30, 33, 102)])
def test_flat_contact_force_matches_the_model_b_table(layout, kind, depth_mm, speed_kmh,
                                                     p_min_kn, p_max_kn):
    """Seed notes section 4.4 b (Model B FE prototype: 63.8 kN, 700 kg, R 0.46 m, mid-span)."""
    dynamics = impulse_responses(tuple(layout.sleepers_x_m))
    mid_span = int(np.argmin(np.abs(dynamics.offsets_m - dynamics.pitch_m / 2)))
    force, = flat_impacts([FlatStrike(1.0, speed_kmh / 3.6, 63.8e3, 700.0, 0.46, kind, depth_mm / 1000,
                                      flat_length_mm(depth_mm, kind, 0.92) / 1000,
                                      dynamics.point[mid_span])])
    assert force.min_force_n / 1e3 == pytest.approx(p_min_kn, abs=3)
    assert force.peak_force_n / 1e3 == pytest.approx(p_max_kn, abs=4)
