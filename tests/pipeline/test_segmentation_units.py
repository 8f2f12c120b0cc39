"""Segmentation building blocks on small hand-made arrays."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from pipeline.segmentation import SegmentationParams, Segmenter, parse_train
from pipeline.segmentation.axles import AxleTracker, fit_line
from pipeline.segmentation.baseline import BlockHistory, BlockStats, ReferenceLine, refit_reference
from pipeline.segmentation.grouping import axle_positions_m, group_axles
from pipeline.segmentation.health import HealthSoFar
from pipeline.segmentation.progress import entry_gratings, least_travel_s
from pipeline.segmentation.pulses import PulseFinder, pulse_centroids
from pipeline.segmentation.stream import GroupStream
from pipeline.segmentation.trigger import activity_reaches
from schemas.layout import hybrid_layout, parse_layout
from schemas.messages import PassageRecord, PassageStarted, WheelWindow


# ----------------------------------------------------------------------------- reference
def test_refit_follows_quiet_blocks_and_keeps_the_old_line_elsewhere():
    old = ReferenceLine(np.full(3, 1550.0), np.full(3, 1e-6), np.zeros(3))
    index = np.arange(0.0, 20000.0, 50.0)  # 400 blocks of 50 samples
    drift = 1550.01 + 2e-7 * index
    means = np.repeat(drift[:, None], 3, axis=1)
    means[100, 0] = np.nan  # a lost block is left out, not read as 0 nm
    quiet = np.zeros((index.size, 3), dtype=bool)
    quiet[:, 0] = True  # column 0: quiet all along, long enough to fit its own slope
    quiet[395:, 1] = True  # column 1: a short stretch fixes the level, the slope stays
    new = refit_reference(old, index, means, quiet, min_span_samples=5000)
    at = new.at(np.array([19975.0, 30000.0]))
    assert at[:, 0] == pytest.approx(1550.01 + 2e-7 * np.array([19975.0, 30000.0]), abs=1e-9)
    assert new.slope_nm_per_sample[1] == 1e-6 and at[0, 1] == pytest.approx(1550.01 + 2e-7 * 19975.0)
    assert np.array_equal(old.at(np.array([30000.0]))[:, 2], at[1:, 2])  # column 2: no quiet block


# ----------------------------------------------------------------------------- pulses
def naive_pulses(strain: np.ndarray, on: float, off: float, min_samples: int):
    """Sample-by-sample Schmitt trigger: the definition the fast finder must match."""
    out = []
    for c in range(strain.shape[1]):
        active, start = False, 0
        for i, s in enumerate(strain[:, c]):
            if not active and s > on:
                active, start = True, i
            elif active and s < off:
                active = False
                if i - start >= min_samples:
                    out.append((c, start, i))
    return sorted(out, key=lambda p: (p[2], p[0]))


def finder_pulses(finder: PulseFinder, strain: np.ndarray, lo: int, hi: int, block_len: int):
    """(column, start, end) of the pulses ``finder`` finds in samples [lo, hi) of ``strain``."""
    part = strain[lo:hi].reshape(-1, block_len, strain.shape[1])
    spans = finder.run(lo, block_len, np.fmin.reduce(part, axis=1), np.fmax.reduce(part, axis=1),
                       np.isnan(part).sum(axis=1), np.ones(strain.shape[1], dtype=bool),
                       lambda b, c: part[b, :, c])
    return list(zip(spans.column.tolist(), spans.start.tolist(), spans.end.tolist()))


def run_finder(strain: np.ndarray, block_len: int, splits: list[int]):
    finder = PulseFinder(strain.shape[1], 15.0, 5.0, 3)
    found = []
    for lo, hi in zip([0] + splits, splits + [strain.shape[0]]):
        found += finder_pulses(finder, strain, lo, hi, block_len)
    return found


def noisy_bumps() -> np.ndarray:
    """Strain, shape (4000, 5): four wheel bumps in noise that crosses both thresholds often,
    5 % lost samples, whole lost blocks and a steady stretch between the thresholds."""
    rng = np.random.default_rng(1)
    n, m = 4000, 5
    t = np.arange(n)
    bumps = sum(60 * np.exp(-0.5 * ((t - c) / 40.0) ** 2) for c in (500, 1400, 1480, 3000))
    strain = bumps[:, None] + rng.normal(0, 4, (n, m))
    strain[rng.random((n, m)) < 0.05] = np.nan
    strain[1000:1100, 2] = np.nan  # whole blocks lost keep the state
    strain[2000:2150, 3] = 30.0  # steady between-the-thresholds stretch
    return strain


def test_pulse_finder_is_the_sample_by_sample_trigger_for_any_run_split():
    strain = noisy_bumps()
    expected = naive_pulses(strain, 15.0, 5.0, 3)
    assert len(expected) > 20
    for splits in ([], [50, 100, 1500], list(range(50, strain.shape[0], 50)), [1950, 2050, 3950]):
        assert run_finder(strain, 50, splits) == expected


@pytest.mark.parametrize("start, stop", [(0, 1050), (0, 1400), (1350, 1450), (1350, 2100)])
def test_a_rewound_pulse_finder_goes_on_as_if_its_run_had_ended_there(start, stop):
    # the segmenter's use: a run from ``start`` is looked at again from ``stop`` on (new
    # reference), its pulses ending before ``stop`` kept; ``stop`` inside pulses (one opened
    # before the run), in a lost and in a steady stretch
    strain = noisy_bumps()
    finder = PulseFinder(strain.shape[1], 15.0, 5.0, 3)
    kept = finder_pulses(finder, strain, 0, start, 50) if start else []
    kept += [p for p in finder_pulses(finder, strain, start, strain.shape[0], 50) if p[2] < stop]
    finder.rewind((stop - start) // 50)
    found = kept + finder_pulses(finder, strain, stop, strain.shape[0], 50)
    assert sorted(found, key=lambda p: (p[2], p[0])) == naive_pulses(strain, 15.0, 5.0, 3)


def test_pulse_centroid_is_the_bump_centre_despite_a_spike():
    t = np.arange(400, dtype=float)
    strain = 100 * np.exp(-0.5 * ((t - 200.3) / 30.0) ** 2)
    strain[230] += 80.0  # an impact spike on the falling side
    finder = PulseFinder(1, 15.0, 5.0, 3)
    part = strain.reshape(8, 50, 1)
    spans = finder.run(0, 50, part.min(axis=1), part.max(axis=1), np.zeros((8, 1), int),
                       np.ones(1, bool), lambda b, c: part[b, :, c])
    centroid = pulse_centroids(spans, lambda i, c: strain[i], 5.0)
    assert spans.column.tolist() == [0]
    assert abs(centroid[0] - 200.3) < 1.5


# ----------------------------------------------------------------------------- progress
def test_least_travel_time_follows_the_kinematics_and_the_top_speed():
    assert least_travel_s(11.0, 10.0, 2.0, 100.0) == pytest.approx(1.0)  # 10 t + t^2 = 11
    assert least_travel_s(11.0, 10.0, 0.0, 100.0) == pytest.approx(1.1)
    assert least_travel_s(11.0, 10.0, 2.0, 5.0) == pytest.approx(2.2)  # never above 5 m/s
    assert least_travel_s(-1.0, 10.0, 2.0, 5.0) == pytest.approx(-0.2)


def test_entry_gratings_skip_unusable_ones_on_each_rail():
    x = np.array([0.0, 0.15, 0.3, 0.0, 0.15, 0.3])
    rails = np.array(["north"] * 3 + ["south"] * 3)
    usable = np.array([False, True, True, True, True, True])
    plus = entry_gratings(x, rails, usable, 0.15, 1)
    minus = entry_gratings(x, rails, usable, 0.15, -1)
    assert plus.columns.tolist() == [1, 3] and plus.distance_m == pytest.approx(0.0)
    assert minus.columns.tolist() == [2, 5] and minus.distance_m == pytest.approx(0.15)


# ----------------------------------------------------------------------------- stream
def stream(counters: Counter, block_len: int = 10) -> GroupStream:
    return GroupStream("foot", 1000.0, 2, block_len, 1000, 20, 0.005, 5000, counters)


def drain(s: GroupStream, final: bool = False) -> list[tuple[int, np.ndarray]]:
    out = []
    while (run := s.next_ready_run(final)) is not None:
        out.append((run.start_index, run.values))
    return out


@pytest.mark.parametrize("per_push", [1, 7, 25])
def test_health_tally_counts_each_block_from_the_passage_start_once(per_push):
    # 60 blocks pushed into a ring of 50 (the slots wrap), checked after every push up to
    # the newest block's time: each block from the passage start on counts once, however
    # the checks fall
    rng = np.random.default_rng(3)
    n_blocks, m = 60, 3
    t_mid = 0.01 * np.arange(n_blocks)
    lost = rng.integers(0, 5, (n_blocks, m))
    ptp = rng.random((n_blocks, m))
    history = BlockHistory(m, capacity=50, block_len=10)
    tally = HealthSoFar(m, t_from_s=0.105)
    for lo in range(0, n_blocks, per_push):
        hi = min(lo + per_push, n_blocks)
        history.push(t_mid[lo:hi], np.arange(lo, hi) * 10.0,
                     BlockStats(np.zeros((hi - lo, m)), ptp[lo:hi], np.zeros((hi - lo, m)), lost[lo:hi]))
        tally.extend(history, t_mid[hi - 1] + 0.001)
    counted = slice(11, n_blocks)
    assert tally.blocks == n_blocks - 11
    assert np.array_equal(tally.lost, lost[counted].sum(axis=0))
    assert np.array_equal(tally.max_ptp(), ptp[counted].max(axis=0))
    assert np.allclose(tally.lost_fraction(10), lost[counted].mean(axis=0) / 10)


def test_stream_blocks_are_aligned_on_absolute_index_whatever_the_batches():
    values = np.arange(200.0).reshape(100, 2)
    whole, pieces = stream(Counter()), stream(Counter())
    whole.write(103, 0.103, values)
    runs_whole = drain(whole, final=True)
    got = []
    for lo in range(0, 100, 7):
        pieces.write(103 + lo, (103 + lo) / 1000, values[lo:lo + 7])
        got += drain(pieces)
    got += drain(pieces, final=True)
    assert runs_whole[0][0] == 100  # first block starts on a multiple of the block length
    stacked = np.vstack([v for _, v in got])
    assert np.array_equal(stacked, np.vstack([v for _, v in runs_whole]), equal_nan=True)
    assert np.isnan(stacked[:3]).all() and stacked[3, 0] == 0.0


def test_stream_counts_duplicates_late_batches_gaps_and_clock_jumps():
    c = Counter()
    s = stream(c)
    s.write(0, 0.0, np.ones((30, 2)))
    s.write(20, 0.020, np.ones((10, 2)))  # duplicate
    assert c["foot.duplicate_batches"] == 1
    s.write(60, 0.060, np.ones((40, 2)))  # 30 samples missing
    assert c["foot.gaps"] == 1 and c["foot.gap_samples"] == 30
    s.write(40, 0.040, 2 * np.ones((10, 2)))  # late, but its block is still open: fills the hole
    runs = drain(s)
    values = np.vstack([v for _, v in runs])
    assert values.shape[0] == 100
    assert np.isnan(values[30:40]).all() and np.isnan(values[50:60]).all()
    assert (values[40:50] == 2).all()
    s.write(10, 0.010, np.ones((5, 2)))  # older than everything processed
    assert c["foot.late_batches"] == 1
    s.write(100, 7.5, np.ones((10, 2)))  # the interrogator clock jumped
    assert c["foot.clock_jumps"] == 1
    assert s.time_of(105) == pytest.approx(7.505)
    assert s.time_of(50) == pytest.approx(0.050)


def test_stream_reports_a_restart_for_a_huge_index_jump_or_an_index_reset():
    s = stream(Counter())
    s.write(0, 0.0, np.ones((10, 2)))
    assert s.write(10_000_000, 1e4, np.ones((10, 2))) == "restart"
    s = stream(Counter())
    s.write(500, 0.5, np.ones((100, 2)))
    drain(s)
    assert s.write(0, 0.7, np.ones((10, 2))) == "restart"  # index back to 0, time went on
    assert s.write(500, 0.5, np.ones((10, 2))) is None  # an old batch replayed by the network


# ----------------------------------------------------------------------------- axles
def test_line_fit_recovers_speed_and_middle_time_and_drops_an_outlier():
    x = np.tile(np.arange(21) * 0.15, 2)
    v, t_mid = -25.0, 3.0
    t = t_mid + (x - 1.5) / v + np.random.default_rng(2).normal(0, 2e-5, x.size)
    t[7] += 0.02  # a spurious pulse
    t_fit, v_fit, inliers = fit_line(x, t, 1.5)
    assert v_fit == pytest.approx(v, rel=2e-3)
    assert t_fit == pytest.approx(t_mid, abs=1e-4)
    assert not inliers[7] and inliers.sum() == x.size - 1


@pytest.mark.parametrize("car, wheelbase, centres", [(25.0, 2.5, 18.0), (12.5, 1.83, 8.2)])
def test_vehicles_are_found_from_axle_spacing(car, wheelbase, centres):
    one = np.array([-centres - wheelbase, -centres + wheelbase, centres - wheelbase,
                    centres + wheelbase]) / 2 + car / 2
    positions = np.concatenate([one + k * car for k in range(3)])
    positions -= positions[0]
    grouping = group_axles(positions * 1.004, 0.15)  # 0.4 % speed error
    assert grouping == [(v, a) for v in (1, 2, 3) for a in (1, 2, 3, 4)]


def test_irregular_spacing_is_left_ungrouped_unless_train_json_says():
    positions = np.array([0.0, 2.5, 5.0, 20.0, 22.5])
    assert group_axles(positions, 0.15) is None
    assert group_axles(positions, 0.15, axles_per_vehicle=4)[4] == (2, 1)


def test_axle_positions_use_the_mean_speed_of_neighbours():
    t = np.array([0.0, 1.0, 2.0])
    v = np.array([10.0, 12.0, 14.0])
    assert axle_positions_m(t, v).tolist() == [0.0, 11.0, 24.0]


# ----------------------------------------------------------------------------- config and input
def test_params_and_train_errors_name_the_field():
    with pytest.raises(ValueError, match="trigger_off_ue"):
        SegmentationParams(trigger_on_ue=5.0, trigger_off_ue=8.0)
    with pytest.raises(ValueError, match="block_s"):
        SegmentationParams(block_s=-1)
    with pytest.raises(ValueError, match="wheel_diameter_m"):
        parse_train({"schema": "trackside.train/1", "wheel_diameter_m": "big"})
    assert parse_train({"train_id": "EMU-1", "axles_per_vehicle": 4}).axles_per_vehicle == 4


def test_feed_rejects_wrong_column_count_and_unknown_group(layout):
    seg = Segmenter(layout)
    with pytest.raises(ValueError, match="42"):
        seg.feed("foot", 0, 0.0, np.zeros((10, 41)))
    with pytest.raises(ValueError, match="unknown sampling group"):
        seg.feed("tail", 0, 0.0, np.zeros((10, 42)))
    with pytest.raises(ValueError, match="2-D"):
        seg.feed("foot", 0, 0.0, np.zeros(42))
    assert seg.counters["malformed_batches"] == 3


# ----------------------------------------------------------------------------- drift, hand-made train
def influence_ue(xi_m: np.ndarray, load_kN: float) -> np.ndarray:
    """Textbook beam-on-elastic-foundation foot strain (peak 2 ue/kN, zero at 0.564 m)."""
    beta = np.pi / (4 * 0.564)
    a = beta * np.abs(xi_m)
    return 2.0 * load_kN * np.exp(-a) * (np.cos(a) - np.sin(a))


def synthetic_foot(layout, duration_s: float, trains: list[tuple[float, float, list[float]]],
                   drift_pm_per_s: float, seed: int = 4) -> np.ndarray:
    """Foot wavelengths: trains (t_front_at_x0 s, v m/s, axle offsets m), drift and noise."""
    sensors = layout.sensors_in("foot")
    rate = layout.group("foot").rate_hz
    t = np.arange(int(duration_s * rate)) / rate
    x = np.array([s.x_m for s in sensors])
    strain = np.zeros((t.size, x.size))
    for t0, v, offsets in trains:
        for off in offsets:
            wheel_x = v * (t - t0) - off * np.sign(v) + (0.0 if v > 0 else 3.0)
            near = np.flatnonzero(np.abs(wheel_x - 1.5) < 6.0)  # the bending dies out beyond
            strain[near] += influence_ue(wheel_x[near, None] - x[None, :], 60.0)
    rng = np.random.default_rng(seed)
    lam0 = np.array([s.lambda0_nm for s in sensors]) + rng.uniform(-0.03, 0.03, x.size)
    drift_nm = drift_pm_per_s * 1e-3 * t[:, None] * rng.uniform(0.5, 1.5, x.size)
    return lam0 + strain * 1e-3 + drift_nm + rng.normal(0, 0.5e-3, strain.shape)


def feed_foot_only(layout, foot: np.ndarray, chunk: int = 500) -> list:
    seg = Segmenter(layout)
    web = np.array([s.lambda0_nm for s in layout.sensors_in("web")])
    events = []
    for lo in range(0, foot.shape[0], chunk):
        part = foot[lo:lo + chunk]
        events += seg.feed("foot", lo, lo / 5000, part)
        web_lo = lo // 5
        events += seg.feed("web", web_lo, web_lo / 1000, np.tile(web, (len(part) // 5, 1)))
    return events + seg.flush()


def test_temperature_drift_alone_never_triggers(layout):
    foot = synthetic_foot(layout, 60.0, [], drift_pm_per_s=1.0)  # 60 pm/min
    assert feed_foot_only(layout, foot) == []


def test_a_train_on_drifting_rails_is_found_with_its_speed_and_direction():
    data = hybrid_layout()
    next(s for s in data["sensors"] if s["id"] == "SF10")["faulty"] = True
    layout = parse_layout(data)
    bogie = [0.0, 2.5, 18.0, 20.5]
    foot = synthetic_foot(layout, 20.0, [(4.0, 12.0, bogie), (13.0, -20.0, bogie)],
                          drift_pm_per_s=1.0)
    events = feed_foot_only(layout, foot)
    records = [e for e in events if isinstance(e, PassageRecord)]
    assert [type(e) for e in events].count(PassageStarted) == 2
    assert [r.axle_count for r in records] == [4, 4]
    assert [r.direction for r in records] == ["+x", "-x"]
    for r, v in zip(records, (12.0, 20.0)):
        for a in r.axles:
            assert a.speed_kmh == pytest.approx(v * 3.6, rel=0.01)
    windows = [e for e in events if isinstance(e, WheelWindow)]
    assert len(windows) == 16
    health = {h.sensor_id: h.status for h in records[0].sensor_health}
    assert health["SF10"] == "excluded" and health["SF09"] == "ok"
    for w in windows:  # the layout's faulty grating is left out of the south rail's windows
        ids = w.header.groups[0].sensor_ids
        assert len(ids) == (21 if w.header.rail == "north" else 20) and "SF10" not in ids
    foot_part = windows[0].strain_ue["foot"]
    # baseline removed: the strain before the wheel arrives is near zero, the peak near 120 ue
    assert abs(np.nanmedian(foot_part[:20])) < 3
    assert 100 < np.nanmax(foot_part) < 140


@pytest.mark.parametrize("stepped, passages", [(2, 0), (3, 1)])
def test_activity_is_the_trigger_rank_largest_strain_so_two_bad_gratings_never_trigger(layout, stepped,
                                                                                      passages):
    # a 100 ue step on two gratings (a bad connector, a loose clamp) is not a train; on three it is
    foot = synthetic_foot(layout, 6.0, [], drift_pm_per_s=0.0)
    k = np.array([s.k_pm_per_ue for s in layout.sensors_in("foot")])
    columns = [3, 17, 30][:stepped]
    foot[3 * 5000:, columns] += 100.0 * k[columns] * 1e-3
    events = feed_foot_only(layout, foot)
    assert [type(e) for e in events].count(PassageStarted) == passages


@pytest.mark.parametrize("n_columns", [0, 2, 7])
def test_activity_reaches_a_level_when_the_rank_largest_strain_does(n_columns):
    rng = np.random.default_rng(4)
    strain = rng.choice([0.0, 5.0, 8.0, 12.0, np.nan], size=(300, 7))  # ties and lost peaks
    columns = np.zeros(7, dtype=bool)
    columns[rng.permutation(7)[:n_columns]] = True
    for rank in (1, 3, 9):
        # the definition: the rank-largest value (NaN as no strain) of the chosen columns
        ordered = -np.sort(-np.nan_to_num(strain[:, columns], nan=-np.inf), axis=1)
        expected = (ordered[:, min(rank, n_columns) - 1] >= 8.0 if n_columns
                    else np.zeros(len(strain), dtype=bool))
        assert np.array_equal(activity_reaches(strain, columns, rank, 8.0), expected)


def test_axle_tracker_bounds_only_the_pulses_released_to_it():
    tracker = AxleTracker(0.0, 3.0, 6, 0.9, 0.25, 1.0, 0.3, 110.0, 0.1, np.array(["north", "south"]))
    x, t = np.array([0.0, 3.0, 1.0]), np.array([2.0, 2.1, -10.0])
    tracker.offer(x, t, np.array([0, 1, 0]), np.stack([t - 0.01, t + 0.01], axis=1))
    assert tracker.earliest_middle_s() == np.inf and tracker.pending == 0
    tracker.release(2)
    # before the first axle every pulse counts as past the middle, at the slowest speed
    past = t - (np.abs(x - 1.5) + 0.1) / 0.3
    assert tracker.earliest_middle_s() == pytest.approx(past[:2].min()) and tracker.pending == 2
    tracker.offer(np.array([0.0]), np.array([1.0]), np.array([1]), np.array([[0.99, 1.01]]))  # the third is gone
    tracker.release(1)
    assert tracker.pending == 3
    assert tracker.earliest_middle_s() == pytest.approx(1.0 - 1.6 / 0.3)


def _wheel_pulses(t_mid_s: float, speed_mps: float, x_m: np.ndarray, half_m: float = 0.3):
    """Pulses of one wheel on every grating at ``x_m``: (x, centroid, span) as the tracker takes them."""
    t = t_mid_s + (x_m - 1.5) / speed_mps
    return x_m, t, np.stack([t - half_m / speed_mps, t + half_m / speed_mps], axis=1)


def test_axle_tracker_takes_a_wheels_split_pulses_as_its_own():
    """A light wheel losing contact on its flat: on seven gratings its pulse dips below the
    off level for 2 cm and rises again, 0.2 m behind; those later pulses once grouped into a
    phantom axle (7 gratings, enough for one).  The next axle, 2.5 m behind, is its own."""
    x = np.linspace(0.0, 3.0, 21)
    columns = np.arange(21)
    tracker = AxleTracker(0.0, 3.0, 6, 0.9, 0.25, 1.0, 0.3, 110.0, 0.1, np.array(["north"] * 21))
    v = 10.0
    _, t, span = _wheel_pulses(1.0, v, x)
    split = np.arange(8, 15)
    span[split, 1] = t[split] + 0.005  # the first part ends 5 cm past the wheel ...
    dip_end = span[split, 1] + 0.02 / v  # ... the strain is back above off 2 cm later
    late_t = t[split] + 0.2 / v
    order = np.argsort(np.concatenate([span[:, 1], late_t + 0.01]))
    all_x = np.concatenate([x, x[split]])[order]
    all_t = np.concatenate([t, late_t])[order]
    all_col = np.concatenate([columns, columns[split]])[order]
    all_span = np.concatenate([span, np.stack([dip_end, late_t + 0.01], axis=1)])[order]
    tracker.offer(all_x, all_t, all_col, all_span)
    tracker.release(all_t.size)
    axles, next_check = tracker.update(10.0)
    assert len(axles) == 1 and axles[0].t_mid_s == pytest.approx(1.0, abs=1e-6) and next_check is None
    assert tracker.pending == 0 and tracker.earliest_middle_s() == np.inf
    count, farthest = tracker.split_pulses[1]
    assert count == split.size and farthest == pytest.approx(0.2, abs=0.01)

    # a split pulse ending after the axle was complete bounds no axle still to come
    tracker.offer(x[-1:], t[-1:] + 0.2 / v, columns[-1:], np.array([[span[-1, 1] + 0.02 / v, t[-1] + 0.3 / v]]))
    tracker.release(1)
    assert tracker.earliest_middle_s() == np.inf

    # the next axle, one wheelbase behind, starts a metre after the first wheel's pulses end
    nx, nt, nspan = _wheel_pulses(1.25, v, x)
    tracker.offer(nx, nt, columns, nspan)
    tracker.release(nt.size)
    axles, _ = tracker.update(np.inf, final=True)
    assert [a.t_mid_s for a in axles] == pytest.approx([1.25])
    assert tracker.split_pulses[1][0] == split.size + 1 and tracker.dropped_clusters == 0
