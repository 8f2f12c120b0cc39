"""Segmentation speed on an 8-car EMU passage, as a multiple of real time, on one core.

Simulates one 8-car EMU (32 axles) at 60 km/h with 1 % lost peaks and a dead grating,
then times :class:`pipeline.segmentation.Segmenter` (CPU time of this process) fed

* as a replay (``trackside replay``/``analyze``): 1 s chunks per group, interleaved;
* as live batches: the interrogator's 10 ms batches, one ``feed`` call each.

It also reports how long after a wheel has left the array (+ the 1.25 m window margin)
its windows are published in the live feed, in stream time.  The live feed only copies
each 10 ms batch into the ring and processes a group once ``process_s`` (100 ms) of new
data is in, so numpy's per-call overhead is paid ten times less often, and windows come
out up to that much later; offline tools get the replay figure by feeding larger chunks
(the output is the same for any chunking).  CPU times on a shared machine grow with its
load: compare ratios measured in the same run.

    .venv/bin/python bench/segmentation_speed.py
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from interrogator_sim import SimBlock, Simulator, load_scenario  # noqa: E402
from pipeline.segmentation import Segmenter  # noqa: E402
from schemas.layout import default_layout  # noqa: E402
from schemas.messages import PassageRecord, WheelWindow  # noqa: E402

SCENARIO = {"schema": "trackside.scenario/1", "seed": 7, "quiet_before_s": 2.0, "quiet_after_s": 2.0,
            "trains": [{"consist": "emu8", "speed_kmh": 60, "gap_before_s": 1.0}],
            "faults": {"lost_peak_fraction": 0.01, "dead_sensors": ["NF05"]}}


def replay_chunks(blocks: list[SimBlock], chunk_s: float) -> list[tuple[str, int, float, np.ndarray]]:
    per_group: dict[str, list[SimBlock]] = {}
    for b in blocks:
        per_group.setdefault(b.group, []).append(b)
    n = int(round(chunk_s / 0.01))
    chunks = []
    for group, bs in per_group.items():
        for j in range(0, len(bs), n):
            part = bs[j:j + n]
            chunks.append((part[0].t0_s, group, part[0].first_sample_index, part[0].t0_s,
                           np.vstack([b.wavelengths_nm for b in part])))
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


def main() -> None:
    layout = default_layout()
    blocks = [b for b in Simulator(load_scenario(SCENARIO), layout).stream(0.01)
              if isinstance(b, SimBlock)]
    duration_s = max(b.t0_s for b in blocks) + 0.01
    live = [(b.group, b.first_sample_index, b.t0_s, b.wavelengths_nm) for b in blocks]
    replay = replay_chunks(blocks, 1.0)
    print(f"8-car EMU at 60 km/h, {duration_s:.1f} s of 66-grating data")
    for name, batches in (("replay, 1 s chunks", replay), ("live, 10 ms batches", live)):
        elapsed, events, emitted_at = timed(layout, batches)
        records = [e for e in events if isinstance(e, PassageRecord)]
        print(f"{name:22s}: {elapsed:6.3f} s CPU -> {duration_s / elapsed:6.1f} x real time "
              f"({records[0].axle_count} axles, {len(events)} events)")
    half_span_plus_margin = 1.5 + 1.25
    lags = [emitted - (e.header.t_center_s + half_span_plus_margin / (e.header.speed_kmh / 3.6))
            for e, emitted in zip(events, emitted_at) if isinstance(e, WheelWindow)]
    print(f"live window latency after the wheel is 1.25 m past the array: "
          f"median {1000 * np.median(lags):.0f} ms, max {1000 * max(lags):.0f} ms (stream time)")


if __name__ == "__main__":
    main()
