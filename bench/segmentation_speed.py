"""Segmentation speed on an 8-car EMU passage, as a multiple of real time, on one core;
window latency and how early the progress events know a train has no axle behind.

Simulates one 8-car EMU (32 axles) at 60 km/h with 1 % lost peaks and a dead grating,
then times :class:`pipeline.segmentation.Segmenter` (CPU time of this process, best of
three runs: the machine is shared) fed

* as a replay (``trackside replay``/``analyze``): 1 s chunks per group, interleaved;
* as live batches: the interrogator's 10 ms batches, one ``feed`` call each.

Both get the samples as the services do: each simulator block goes through the frame
format (``services/sim_service.py`` encodes it, the segment service decodes it; a
recording's batches are decoded and joined per 1 s by ``trackside replay``), so the rows
arrive C-ordered.  The simulator's own arrays are column-major views: fed as they are, the
ring writes would transpose them (~5 ms more over this stream than from decoded batches).

Both include the PassageProgress events (every 20 ms of stream time while the train is
on the array).  The live feed only copies each 10 ms batch into the ring and processes a
group once ``process_s`` (100 ms) of new data is in, or earlier when something is due
(an axle may complete, a window's end is in): numpy's per-call overhead is paid rarely
and windows still come out a few ms after their end.

Window latency: stream time from when a wheel is 1.25 m past the last grating (the end
of its window, the earliest its windows can exist) until the feed call that returns
them.  Early certainty: the same train at 50 km/h; stream time from when its last axle
passes the last grating until a progress event's ``t_known_s`` says no axle is within
5.5 m behind it (``t_known_s >= t_mid_last + 5.5 m / v``).  CPU times on a shared machine
grow with its load: compare ratios measured in the same run.

    .venv/bin/python bench/segmentation_speed.py
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import dataclasses

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from interrogator_sim import SimBlock, Simulator, load_scenario  # noqa: E402
from pipeline.segmentation import Segmenter  # noqa: E402
from schemas import frames  # noqa: E402
from schemas.layout import default_layout  # noqa: E402
from schemas.messages import PassageProgress, PassageRecord, WheelWindow  # noqa: E402

SCENARIO = {"schema": "trackside.scenario/1", "seed": 7, "quiet_before_s": 2.0, "quiet_after_s": 2.0,
            "trains": [{"consist": "emu8", "speed_kmh": 60, "gap_before_s": 1.0}],
            "faults": {"lost_peak_fraction": 0.01, "dead_sensors": ["NF05"]}}
HALF_ARRAY_M = 1.5
WINDOW_MARGIN_M = 1.25
BEHIND_M = 5.5


def simulated(scenario: dict, layout) -> list[SimBlock]:
    """The scenario's 10 ms blocks, wavelengths as decoded from the frame format."""
    return [received(b, layout) for b in Simulator(load_scenario(scenario), layout).stream(0.01)
            if isinstance(b, SimBlock)]


def received(block: SimBlock, layout) -> SimBlock:
    """``block`` after the wire: encoded as the simulator service publishes it, decoded as
    the segment service reads it (a read-only C-ordered array over the payload)."""
    batch = frames.FrameBatch(site=layout.site, group=block.group, first_sample_index=block.first_sample_index,
                              t0_ns=round(block.t0_s * 1e9), rate_hz=layout.group(block.group).rate_hz,
                              layout_id=0, wavelengths_nm=block.wavelengths_nm)
    return dataclasses.replace(block, wavelengths_nm=frames.decode(frames.encode(batch)).wavelengths_nm)


def replay_chunks(blocks: list[SimBlock], chunk_s: float) -> list[tuple[str, int, float, np.ndarray]]:
    per_group: dict[str, list[SimBlock]] = {}
    for b in blocks:
        per_group.setdefault(b.group, []).append(b)
    n = int(round(chunk_s / 0.01))
    chunks = []
    for group, bs in per_group.items():
        for j in range(0, len(bs), n):
            part = bs[j:j + n]
            # joined as ``trackside replay`` joins a recording's batches
            chunks.append((part[0].t0_s, group, part[0].first_sample_index, part[0].t0_s,
                           np.concatenate([b.wavelengths_nm for b in part])))
    chunks.sort(key=lambda c: (c[0], c[1]))
    return [c[1:] for c in chunks]


def timed(layout, batches) -> tuple[float, list, list[float]]:
    """CPU seconds to segment ``batches``, the events, and per-event stream time of emission."""
    seg = Segmenter(layout)  # allocation of the ring buffers is not part of the stream
    events, emitted_at = [], []
    start = time.process_time()
    for group, first, t0, values in batches:
        out = seg.feed(group, first, t0, values)
        events += out
        emitted_at += [t0 + len(values) / layout.group(group).rate_hz] * len(out)
    out = seg.flush()
    elapsed = time.process_time() - start
    return elapsed, events + out, emitted_at + [np.inf] * len(out)


def live_batches(blocks: list[SimBlock]) -> list[tuple[str, int, float, np.ndarray]]:
    return [(b.group, b.first_sample_index, b.t0_s, b.wavelengths_nm) for b in blocks]


def main() -> None:
    layout = default_layout()
    blocks = simulated(SCENARIO, layout)
    duration_s = max(b.t0_s for b in blocks) + 0.01
    print(f"8-car EMU at 60 km/h, {duration_s:.1f} s of 66-grating data (CPU time, best of 3)")
    for name, batches in (("replay, 1 s chunks", replay_chunks(blocks, 1.0)),
                          ("live, 10 ms batches", live_batches(blocks))):
        elapsed, events, emitted_at = min((timed(layout, batches) for _ in range(3)), key=lambda r: r[0])
        records = [e for e in events if isinstance(e, PassageRecord)]
        progress = sum(isinstance(e, PassageProgress) for e in events)
        print(f"{name:22s}: {elapsed:6.3f} s CPU -> {duration_s / elapsed:6.1f} x real time "
              f"({records[0].axle_count} axles, {len(events)} events, {progress} of them progress)")
    lags = [emitted - (e.header.t_center_s + (HALF_ARRAY_M + WINDOW_MARGIN_M) / (e.header.speed_kmh / 3.6))
            for e, emitted in zip(events, emitted_at) if isinstance(e, WheelWindow)]
    print(f"live window latency after the wheel is {WINDOW_MARGIN_M} m past the array (its window's end): "
          f"median {1000 * np.median(lags):.0f} ms, max {1000 * max(lags):.0f} ms (stream time)")

    at_50 = {**SCENARIO, "trains": [{**SCENARIO["trains"][0], "speed_kmh": 50}]}
    _, events, emitted_at = timed(layout, live_batches(simulated(at_50, layout)))
    last = next(e for e in events if isinstance(e, PassageRecord)).axles[-1]
    v = last.speed_kmh / 3.6
    known_at = next(emitted for e, emitted in zip(events, emitted_at)
                    if isinstance(e, PassageProgress) and e.t_known_s >= last.t_s + BEHIND_M / v)
    print(f"8-car EMU at 50 km/h: no axle within {BEHIND_M} m behind the last one is known "
          f"{1000 * (known_at - (last.t_s + HALF_ARRAY_M / v)):.0f} ms after it passed the last grating "
          f"(stream time; an axle {BEHIND_M} m behind would reach the first grating "
          f"{1000 * (BEHIND_M - 2 * HALF_ARRAY_M) / v:.0f} ms after it)")


if __name__ == "__main__":
    main()
