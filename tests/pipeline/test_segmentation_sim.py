"""Segmentation of simulated passages, scored against the simulator's ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.segmentation import SegmentationParams, Segmenter
from schemas.keys import passage_id
from schemas.messages import PassageProgress, PassageRecord, PassageStarted, WheelWindow
from tests.pipeline.conftest import feed_blocks, rechunked, scenario, simulate


def split(events):
    starts = [e for e in events if isinstance(e, PassageStarted)]
    windows = [e for e in events if isinstance(e, WheelWindow)]
    records = [e for e in events if isinstance(e, PassageRecord)]
    return starts, windows, records


def assert_progress_is_certain(events, truths) -> list[PassageProgress]:
    """Every progress event keeps the PassageProgress promise, for the segmenter's own
    axles and for the simulator's truth (within the timing tolerance of the axle test):
    each axle at the array middle by ``t_known_s`` is among the first ``axles_published``,
    whose windows all came out before it.
    Returns the progress events."""
    records = [e for e in events if isinstance(e, PassageRecord)]
    progress = [e for e in events if isinstance(e, PassageProgress)]
    assert progress
    for e in progress:  # valid messages, as a subscriber reads them
        assert PassageProgress.model_validate_json(e.model_dump_json(by_alias=True)) == e
    for record, truth in zip(records, truths):
        out: set[tuple[int, str]] = set()
        mine = []
        for e in events:
            if isinstance(e, WheelWindow) and e.header.passage_id == record.passage_id:
                out.add((e.header.axle_index, e.header.side))
            elif isinstance(e, PassageProgress) and e.passage_id == record.passage_id:
                mine.append(e)
                n = e.axles_published
                assert {(i, s) for i in range(1, n + 1) for s in ("left", "right")} <= out
                assert sum(a.t_s <= e.t_known_s for a in record.axles) <= n
                # the truth's middle times, up to the segmenter's timing error
                assert sum(a.t_s + max(0.005, 0.05 / (a.speed_kmh / 3.6)) <= e.t_known_s
                           for a in truth.axles) <= n
                assert e.direction in (None, record.direction)
        assert mine, record.passage_id
        assert [e.t_known_s for e in mine] == sorted(e.t_known_s for e in mine)
        assert mine[-1].axles_published == record.axle_count  # nothing is left to the record
        # health so far agrees with the record's at the end
        assert ({(h.sensor_id, h.status) for h in mine[-1].sensor_health}
                == {(h.sensor_id, h.status) for h in record.sensor_health if h.status != "ok"})
    return progress


def train(consist: str, speed_kmh: float, direction: str, vehicles: int, **extra) -> dict:
    return {"consist": consist, "vehicles": vehicles, "speed_kmh": speed_kmh,
            "direction": direction, "gap_before_s": 1.0, **extra}


CASES = [
    ("emu8", 10, "+x", 1),  # 5.6 s of quiet track between the bogies of one car
    ("metro6", 60, "-x", 2),
    ("freight4_empty", 80, "+x", 3),  # 25 kN wheels
    ("freight4_loaded", 30, "-x", 3),
    ("emu8", 160, "-x", 2),
    ("emu8", 350, "+x", 2),
    ("emu8", 300, "-x", 1),
    ("freight4_loaded", 120, "+x", 3),  # 1.83 m wheelbase, 2.47 m between wagons
]


@pytest.mark.parametrize("consist, speed_kmh, direction, vehicles", CASES)
def test_every_axle_found_with_speed_direction_numbering_and_side(layout, consist, speed_kmh,
                                                                  direction, vehicles):
    blocks, truths = simulate(scenario([train(consist, speed_kmh, direction, vehicles)]))
    events = feed_blocks(Segmenter(layout), blocks)
    starts, windows, records = split(events)
    assert_progress_is_certain(events, truths)
    truth = truths[0]
    x_of = {sensor.id: sensor.x_m for sensor in layout.sensors}
    assert len(starts) == len(records) == 1
    rec = records[0]
    assert rec.direction == truth.direction == direction
    assert rec.axle_count == len(truth.axles)
    assert rec.passage_id == passage_id(layout.site, rec.t_start_s) == starts[0].passage_id
    for got, want in zip(rec.axles, truth.axles):
        assert got.index == want.index
        assert got.speed_kmh == pytest.approx(want.speed_kmh, rel=0.01)
        assert abs(got.t_s - want.t_s) < max(0.005, 0.05 / (want.speed_kmh / 3.6))
    assert [(a.vehicle, a.axle_in_vehicle) for a in rec.axles] == [
        (k // 4 + 1, k % 4 + 1) for k in range(rec.axle_count)]
    assert rec.t_start_s < truth.axles[0].t_s < truth.axles[-1].t_s < rec.t_end_s
    # the dead grating is found, excluded from the windows and reported
    health = {h.sensor_id: h for h in rec.sensor_health}
    assert health["NF05"].status == "dead" and health["NF05"].lost_fraction == 1.0
    assert health["NF04"].status == "ok" and 0.0 < health["NF04"].lost_fraction < 0.05
    assert any("NF05" in note for note in rec.degraded)
    # two windows per axle, sides and rails as the truth has them
    assert len(windows) == 2 * rec.axle_count
    truth_rail = {(a.index, w.side): w.rail for a in truth.axles for w in a.wheels}
    for w in windows:
        h = w.header
        assert truth_rail[(h.axle_index, h.side)] == h.rail
        assert h.rail == layout.side_rail(h.side, direction)
        foot = next(g for g in h.groups if g.group == "foot")
        web = next(g for g in h.groups if g.group == "web")
        assert foot.rate_hz == 5000 and web.rate_hz == 1000
        assert len(foot.sensor_ids) == (20 if h.rail == "north" else 21)
        assert "NF05" not in foot.sensor_ids and len(web.sensor_ids) == 12
        # every grating sees the wheel's bump inside the window, when the wheel is over it
        strain = w.strain_ue["foot"]
        x = np.array([x_of[sid] for sid in foot.sensor_ids])
        t_over = h.t_center_s + (x - 1.5) / (h.speed_kmh / 3.6) * (1 if direction == "+x" else -1)
        rows = np.round((t_over - foot.t0_s) * foot.rate_hz).astype(int)
        assert (rows > 0.15 * len(strain)).all() and (rows < 0.85 * len(strain)).all()
        near = np.array([np.nanmax(strain[r - 3:r + 4, j]) for j, r in enumerate(rows)])
        assert (near > 0.8 * np.nanmax(strain, axis=0)).all()
        # read-only, as a decoded window is: it may share memory with its axle's other wheel
        assert not any(a.flags.writeable for a in w.strain_ue.values())


def test_progress_knows_the_track_behind_the_last_axle_is_empty_long_before_the_record(layout):
    """At 50 km/h an axle 5.5 m behind the last one would reach the first grating 180 ms
    after the last one has left the array; its pulse there would end 0.6 m later.  The
    progress events say there is none soon after, and their promise holds."""
    blocks, truths = simulate(scenario([train("emu8", 50, "+x", 1)]))
    seg = Segmenter(layout)
    events, emitted_at = [], []
    for b in blocks:
        out = seg.feed(b.group, b.first_sample_index, b.t0_s, b.wavelengths_nm)
        events += out
        emitted_at += [b.t0_s + len(b.wavelengths_nm) / layout.group(b.group).rate_hz] * len(out)
    events += seg.flush()
    assert_progress_is_certain(events, truths)
    record = split(events)[2][0]
    last = record.axles[-1]
    v = last.speed_kmh / 3.6
    known = next(i for i, e in enumerate(events)
                 if isinstance(e, PassageProgress) and e.t_known_s >= last.t_s + 5.5 / v)
    assert events[known].axles_published == record.axle_count
    after_leaving_s = emitted_at[known] - (last.t_s + 1.5 / v)
    assert (5.5 - 3.0 + 0.6) / v - 0.02 < after_leaving_s < 0.35  # measured 0.30 s
    assert known < events.index(record)


def test_chunking_does_not_change_a_single_bit(layout):
    blocks, _ = simulate(scenario([train("metro6", 100, "-x", 1)],
                                  faults={"lost_peak_fraction": 0.01, "dead_sensors": ["SF11"],
                                          "spikes_per_s": 0.5}))
    encoded = []
    for frames in ({"foot": 1, "web": 1}, {"foot": 37, "web": 37}, {"foot": 50, "web": 10},
                   {"foot": 10 ** 7, "web": 10 ** 7}):
        seg = Segmenter(layout)
        events = []
        for group, first, t0, values in rechunked(blocks, layout, frames):
            events += seg.feed(group, first, t0, values)
        events += seg.flush()
        encoded.append([e.encode() if isinstance(e, WheelWindow) else e.model_dump_json()
                        for e in events])
    assert sum(isinstance(e, (PassageStarted, WheelWindow, PassageRecord)) for e in events) == 1 + 8 + 1
    assert sum(isinstance(e, PassageProgress) for e in events) > 20
    for other in encoded[1:]:
        assert other == encoded[0]


def test_two_trains_ten_seconds_apart_are_two_passages(layout):
    trains = [train("emu8", 80, "+x", 1), {**train("metro6", 60, "-x", 1), "gap_before_s": 40.0}]
    blocks, truths = simulate(scenario(trains))
    events = feed_blocks(Segmenter(layout), blocks)
    starts, windows, records = split(events)
    assert_progress_is_certain(events, truths)
    assert len(starts) == len(records) == 2
    assert [r.axle_count for r in records] == [len(t.axles) for t in truths] == [4, 4]
    assert [r.direction for r in records] == ["+x", "-x"]
    assert records[0].t_end_s < records[1].t_start_s
    assert len(windows) == 16


def test_a_train_stopping_on_the_array_is_one_passage(layout):
    # the third axle halts about 0.5 m into the array for four seconds, then the train leaves
    stopping = {"consist": "emu8", "vehicles": 1, "direction": "+x", "gap_before_s": 1.0,
                "speed_profile": [[0, 15], [5, 15], [7, 0], [11, 0], [14, 15]]}
    blocks, truths = simulate(scenario([stopping]))
    events = feed_blocks(Segmenter(layout), blocks)
    starts, windows, records = split(events)
    assert_progress_is_certain(events, truths)
    assert len(starts) == len(records) == 1
    assert records[0].axle_count == len(truths[0].axles) == 4
    assert len(windows) == 8


def test_stream_faults_are_counted_and_flag_the_passage(layout):
    blocks, truths = simulate(scenario([train("emu8", 60, "+x", 1)],
                                       faults={"lost_peak_fraction": 0.2,
                                               "dropped_batches_per_min": 60.0,
                                               "clock_jitter_s": 5e-5,
                                               "stuck_sensors": ["SF03"]}))
    seg = Segmenter(layout)
    events = []
    for k, b in enumerate(blocks):
        events += seg.feed(b.group, b.first_sample_index, b.t0_s, b.wavelengths_nm)
        if k % 97 == 0:  # the network repeats a batch now and then
            events += seg.feed(b.group, b.first_sample_index, b.t0_s, b.wavelengths_nm)
    events += seg.flush()
    _, windows, records = split(events)
    assert len(records) == 1 and records[0].axle_count == 4 and len(windows) == 8
    assert_progress_is_certain(events, truths)  # dropped batches hide the entry gratings
    c = seg.counters
    assert c["foot.duplicate_batches"] > 0 and c["foot.gaps"] > 0
    assert c["foot.clock_jumps"] == 0  # 50 us jitter is not a clock jump
    assert any("lost peaks" in note for note in records[0].degraded)
    health = {h.sensor_id: h.status for h in records[0].sensor_health}
    assert health["SF03"] == "stuck" and health["SF04"] == "ok"
    assert all("SF03" not in w.header.groups[0].sensor_ids for w in windows)


def test_train_json_sets_id_diameter_and_vehicle_grouping(layout):
    blocks, _ = simulate(scenario([train("freight4_loaded", 40, "+x", 2)]))
    seg = Segmenter(layout, train={"schema": "trackside.train/1", "train_id": "C80-7",
                                   "wheel_diameter_m": 0.84, "axles_per_vehicle": 4})
    _, windows, records = split(feed_blocks(seg, blocks))
    assert records[0].train_id == "C80-7"
    assert {w.header.wheel_diameter_m for w in windows} == {0.84}
    assert records[0].axles[5].vehicle == 2 and records[0].axles[5].axle_in_vehicle == 2


def test_a_never_ending_passage_is_capped_and_the_trigger_recovers(layout):
    blocks, _ = simulate(scenario([{**train("emu8", 60, "+x", 1), "gap_before_s": 8.0}], faults={}))
    params = SegmentationParams(max_passage_s=5.0)
    # a permanent 50 pm step on every foot grating at 3 s looks like a train that never leaves
    stepped = []
    for b in blocks:
        values = b.wavelengths_nm
        if b.group == "foot" and b.t0_s >= 3.0:
            values = values + 0.05
        stepped.append((b.group, b.first_sample_index, b.t0_s, values))
    seg = Segmenter(layout, params)
    events = []
    for item in stepped:
        events += seg.feed(*item)
    events += seg.flush()
    _, _, records = split(events)
    assert seg.counters["passages_capped"] == 1
    assert len(records) == 2
    assert "cap" in " ".join(records[0].degraded) and records[0].axle_count == 0
    assert records[1].axle_count == 4  # the real train after the step is still found


def test_swapped_batches_are_put_back_in_order(layout):
    blocks, _ = simulate(scenario([train("metro6", 60, "+x", 1)]))
    in_order = feed_blocks(Segmenter(layout), blocks)
    swapped = list(blocks)
    for k in range(40, len(swapped) - 3, 40):  # every 40th pair of same-group batches swapped
        swapped[k], swapped[k + 2] = swapped[k + 2], swapped[k]
    seg = Segmenter(layout)
    events = feed_blocks(seg, swapped)
    assert seg.counters["foot.gaps"] > 0 and seg.counters["foot.late_batches"] == 0
    assert [e.encode() for e in events if isinstance(e, WheelWindow)] == [
        e.encode() for e in in_order if isinstance(e, WheelWindow)]


def test_a_nan_storm_inside_a_passage_is_survived_and_reported(layout):
    blocks, truths = simulate(scenario([train("emu8", 60, "+x", 1)]))
    t_storm = truths[0].axles[1].t_s + 0.2  # between the bogies
    stormy = []
    for b in blocks:
        values = b.wavelengths_nm
        if t_storm <= b.t0_s < t_storm + 0.3:
            values = np.full_like(values, np.nan)
        stormy.append((b.group, b.first_sample_index, b.t0_s, values))
    seg = Segmenter(layout)
    events = []
    for item in stormy:
        events += seg.feed(*item)
    events += seg.flush()
    _, _, records = split(events)
    assert len(records) == 1 and records[0].axle_count == 4
    assert_progress_is_certain(events, truths)
    assert any("lost peaks" in note for note in records[0].degraded)
    assert seg.counters["foot.nan_samples"] > 0.3 * 5000 * 42


def test_a_replay_of_the_recorded_stretch_reproduces_the_live_windows(layout):
    """The recorder keeps 14 s of raw data before a passage; replaying only that stretch
    (its clock set by another batch than the live run's, on an epoch time scale) gives
    the same strain, speeds and sample ranges."""
    blocks, _ = simulate(scenario([{**train("emu8", 60, "+x", 1), "gap_before_s": 20.0}]))
    start_ns = 1_765_600_000_123_456_789

    def run(selected):
        seg = Segmenter(layout)
        events = []
        for b, t0 in selected:
            events += seg.feed(b.group, b.first_sample_index, t0, b.wavelengths_nm)
        return split(events + seg.flush())

    stamped = [(b, (start_ns + round(b.first_sample_index / layout.group(b.group).rate_hz * 1e9)) / 1e9)
               for b in blocks]
    _, live_windows, live_records = run(stamped)
    t_start = live_records[0].t_start_s
    _, replay_windows, replay_records = run([(b, t0) for b, t0 in stamped if t0 >= t_start - 14.0])
    assert replay_records[0].passage_id == live_records[0].passage_id
    assert len(replay_windows) == len(live_windows) == 8
    for live, replay in zip(live_windows, replay_windows):
        assert replay.header.speed_kmh == live.header.speed_kmh
        for g_live, g_replay in zip(live.header.groups, replay.header.groups):
            assert g_replay.first_sample_index == g_live.first_sample_index
            assert abs(g_replay.t0_s - g_live.t0_s) < 1e-6  # one float step at epoch times
        for group, strain in live.strain_ue.items():
            assert np.array_equal(replay.strain_ue[group], strain, equal_nan=True)


def test_a_slow_train_on_fast_drifting_rails_keeps_its_axle_count(layout):
    """Temperature drift inside a slow passage (here 6x the default swing over a 30 s
    passage, as much offset as the default over the thesis's 70 s test I runs at 10 km/h)
    once lifted the quiet track between bogies over the pulse threshold: extra axles
    appeared in the gaps.  The reference is now refitted in every car's bogie gap."""
    flats = {"1/right": {"flats": [{"depth_mm": 0.353, "kind": "fresh", "position_deg": 40.0},
                                   {"depth_mm": 0.195, "kind": "fresh", "position_deg": 220.0}]},
             "6/right": {"flats": [{"depth_mm": 0.062, "kind": "fresh", "position_deg": 100.0}]}}
    slow = {**train("emu8", 10, "+x", 3), "gap_before_s": 0.0, "wheels": flats}
    blocks, truths = simulate(scenario([slow], seed=5, readout={"drift_common_pm": 120.0}))

    def segmented(frames: dict[str, int]) -> list:
        seg = Segmenter(layout)
        events = []
        for group, first, t0, values in rechunked(blocks, layout, frames):
            events += seg.feed(group, first, t0, values)
        return events + seg.flush()

    events = segmented({"foot": 5000, "web": 1000})
    _, windows, records = split(events)
    truth = truths[0]
    assert len(records) == 1 and records[0].axle_count == len(truth.axles) == 12
    for got, want in zip(records[0].axles, truth.axles):
        assert got.speed_kmh == pytest.approx(want.speed_kmh, rel=0.01)
        assert abs(got.t_s - want.t_s) < 0.02
    # the last car's wheels are measured from the unloaded rail, not from a drifted line:
    # at the start of axle 11's windows (wheel 1.25 m before the array, axle 10 15.5 m
    # ahead) the gratings past the array middle are more than 2.75 m from any wheel
    for w in (w for w in windows if w.header.axle_index == 11):
        foot = w.strain_ue["foot"]
        head = foot[: foot.shape[0] // 10, foot.shape[1] // 2:]
        assert abs(np.nanmedian(head)) < 3.0
        web = w.strain_ue["web"]  # refitted alike (the drift reached ~27 ue here)
        assert abs(np.nanmedian(web[: web.shape[0] // 10])) < 3.0
    # refits land on the same blocks for any split, and with the whole 33 s foot stream fed
    # before the web one (longer than the 30 s ring) every window keeps its foot part
    encoded = [e.encode() if isinstance(e, WheelWindow) else e.model_dump_json() for e in events]
    for frames in ({"foot": 37, "web": 37}, {"foot": 10 ** 7, "web": 10 ** 7}):
        assert [e.encode() if isinstance(e, WheelWindow) else e.model_dump_json()
                for e in segmented(frames)] == encoded


def test_a_train_tripling_its_speed_between_bogies_keeps_every_axle(layout):
    # 10 km/h over the first bogie, about 35 km/h at the next one 13 m behind: the previous
    # axle's speed lumps the next two axles together unless each grating's first pulse leads
    accelerating = {"consist": "metro6", "vehicles": 2, "direction": "+x", "gap_before_s": 1.0,
                    "speed_profile": [[0, 20], [2, 10], [5, 60]]}
    blocks, truths = simulate(scenario([accelerating]))
    events = feed_blocks(Segmenter(layout), blocks)
    _, windows, records = split(events)
    assert_progress_is_certain(events, truths)
    truth = truths[0]
    assert len(records) == 1 and records[0].axle_count == len(truth.axles) == 8
    speeds = [a.speed_kmh for a in truth.axles]
    assert max(speeds) > 2.5 * min(speeds)
    # axle 1 crosses at the profile's kink (braking turns into 4.6 m/s2 of acceleration
    # at once): its speed is the crossing's, not the kink's
    assert records[0].axles[0].speed_kmh == pytest.approx(truth.axles[0].speed_kmh, rel=0.15)
    for got, want in zip(records[0].axles[1:], truth.axles[1:]):
        assert got.speed_kmh == pytest.approx(want.speed_kmh, rel=0.01)
    assert records[0].acceleration_mps2 > 1.0


def test_a_light_wheel_losing_contact_on_its_flat_is_still_one_axle(layout):
    """An empty wagon's 25 kN wheel with a 0.33 mm flat leaves the rail after the impact: its
    strain dips below the pulse trigger's off level and rises again, and the later pulses
    once made a second "axle" 0.3 m behind (the randomised flat benchmark, seed 1 train 3)."""
    flats = {"1/left": {"flats": [{"depth_mm": 0.328, "kind": "rounded", "position_deg": 141.8}]},
             "3/right": {"flats": [{"depth_mm": 0.214, "kind": "rounded", "position_deg": 203.1}]}}
    empty = {**train("freight4_empty", 41.4, "+x", 1), "wheels": flats}
    blocks, truths = simulate(scenario([empty], seed=1003))
    events = feed_blocks(Segmenter(layout), blocks)
    _, windows, records = split(events)
    truth = truths[0]
    assert len(records) == 1 and records[0].axle_count == len(truth.axles) == 4
    for got, want in zip(records[0].axles, truth.axles):
        assert abs(got.t_s - want.t_s) < 0.01
    assert len(windows) == 8
    # the wheel's own dip is reported as what it is, and does not mark the data degraded
    assert any(note.startswith("axle 1:") and "split pulses" in note for note in records[0].observations)
    assert not any("split" in note for note in records[0].degraded)


def test_a_replay_from_the_recorded_margin_keeps_the_live_clock_bit_for_bit(layout):
    """A recording starts long after the live segmenter's first batch (the block history
    ring wraps inside the second train's baseline fit: its sums must not follow the ring's
    slot order); with the clock the live passage record names, re-segmenting
    it gives the live windows, every bit."""
    trains = [train("emu8", 80, "+x", 1), {**train("metro6", 60, "-x", 1), "gap_before_s": 40.0}]
    blocks, _ = simulate(scenario(trains, seed=5, quiet_before_s=3.0))
    live = feed_blocks(Segmenter(layout), blocks)
    _, live_windows, live_records = split(live)
    second = live_records[1]
    recorded = [b for b in blocks if b.t0_s >= second.t_start_s - 11.5]  # the file's margin
    assert recorded[0].t0_s > live_records[0].t_end_s, "the recording holds the second train only"

    def second_train(clock):
        _, windows, records = split(feed_blocks(Segmenter(layout, clock=clock), recorded))
        return [w.encode() for w in windows], records[-1]

    replayed_windows, replayed_record = second_train(second.clock)
    assert replayed_windows == [w.encode() for w in live_windows if w.header.passage_id == second.passage_id]
    assert replayed_record == second
    unseeded_windows, _ = second_train(None)
    assert unseeded_windows != replayed_windows, "without the live clock the times differ in the last bits"
