"""Throughput of the flat detector on one 8-car passage, and its early-verdict latency.

Simulates and segments one thesis test I passage (8-car EMU, 64 wheels, four of them
flat) per speed, then, on a site state learned from that passage:

- times ``detect_flats`` (CPU time of this process, best of ``--repeat``) and prints
  passage duration / detection time;
- feeds the windows and progress messages every 50 ms of stream time (made from the
  passage record, as the segmenter's contract says) in time order to a ``FlatPassage``
  and prints the CPU time of the calls that released verdicts (the latency a live worker
  adds after a wheel's windows and its context have arrived; the objects made before are
  frozen out of the garbage collector's passes, as the worker's start-up objects are) and how long after its axle
  passed the array middle each wheel was released, in stream time.

Run it on an otherwise idle core: the figures are measured in one run, not a promise.

    .venv/bin/python bench/flat_throughput.py                 # 10 and 50 km/h
    .venv/bin/python bench/flat_throughput.py --speeds 10 30 50 80 120 --set ringing_reach_m=10.18
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import simulate_and_segment  # noqa: E402

from interrogator_sim.thesis import thesis_test1_scenario  # noqa: E402
from pipeline.flat import FlatParams, FlatPassage, context_distance_m, detect_flats  # noqa: E402
from schemas.layout import default_layout  # noqa: E402
from schemas.messages import PassageProgress, PassageStarted, WheelWindow  # noqa: E402
from services.runtime import freeze_startup_objects  # noqa: E402

PROGRESS_STEP_S = 0.05


def stream_events(passage, windows) -> list:
    """Windows at their wheel's middle-of-array time, progress every PROGRESS_STEP_S, in time order."""
    progress = [PassageProgress(passage_id=passage.passage_id, site=passage.site, layout_id=passage.layout_id,
                                t_known_s=float(t), axles_published=sum(a.t_s <= t for a in passage.axles),
                                direction=passage.direction, sensor_health=passage.sensor_health)
                for t in np.arange(passage.t_start_s, passage.t_end_s, PROGRESS_STEP_S)]
    events = [(w.header.t_center_s, 0, w) for w in windows] + [(p.t_known_s, 1, p) for p in progress]
    return [e for _, _, e in sorted(events, key=lambda e: (e[0], e[1]))]


def early_latency(layout, passage, windows, params, state) -> tuple[list[float], list[float], int]:
    """CPU s of each releasing call, stream s from axle middle to release per wheel, wheels released."""
    started = PassageStarted(passage_id=passage.passage_id, site=passage.site, layout_id=passage.layout_id,
                             t_start_s=passage.t_start_s)
    flats = FlatPassage(layout, started, params, state)
    t_mid = {(w.header.axle_index, w.header.side): w.header.t_center_s for w in windows}
    cpu, waits = [], []
    for event in stream_events(passage, windows):
        start = time.process_time()
        if isinstance(event, WheelWindow):
            released = flats.add_window(event)
            now = event.header.t_center_s
        else:
            released = flats.add_progress(event)
            now = event.t_known_s
        if released:
            cpu.append(time.process_time() - start)
            waits += [now - t_mid[key] for key in released]
    return cpu, waits, len(waits)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--speeds", type=float, nargs="+", default=[10.0, 50.0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                        help="FlatParams fields to override (numbers), e.g. ringing_reach_m=10.18")
    args = parser.parse_args()
    warnings.simplefilter("ignore", UserWarning)
    layout = default_layout()
    params = FlatParams(**{k: float(v) for k, v in (item.split("=", 1) for item in args.set)})
    half_array_m = 0.5 * float(np.ptp([s.x_m for s in layout.sensors if s.mount == "foot"]))
    print(f"context reach {context_distance_m(params):.2f} m")
    for speed in args.speeds:
        passages, _ = simulate_and_segment(layout, thesis_test1_scenario(speed, 1))
        passage, windows = max(passages, key=lambda p: len(p[1]))
        _, state = detect_flats(layout, passage, windows, params, None)  # warm-up, learned state
        _, state = detect_flats(layout, passage, windows, params, state)  # the ideal now counts
        best = float("inf")
        for _ in range(args.repeat):
            start = time.process_time()
            detect_flats(layout, passage, windows, params, state)
            best = min(best, time.process_time() - start)
        duration = passage.t_end_s - passage.t_start_s
        print(f"{speed:g} km/h: {len(windows)} wheels, passage {duration:.1f} s, detection "
              f"{best * 1e3:.0f} ms CPU -> {duration / best:.0f}x real time")
        freeze_startup_objects()  # as `trackside detect` does: no ~30 ms collector pass over the imports
        cpu, waits, released = early_latency(layout, passage, windows, params, state)
        if cpu:
            print(f"  early verdicts: {released} of {len(windows)} wheels before the passage end; releasing "
                  f"call CPU median {np.median(cpu) * 1e3:.1f} ms, max {max(cpu) * 1e3:.1f} ms; released "
                  f"{np.median(waits):.2f} s (median), {max(waits):.2f} s (max) of stream time after "
                  f"the axle passed the array middle, {max(waits) - half_array_m / (speed / 3.6):.2f} s (max) "
                  "after it left the array")


if __name__ == "__main__":
    main()
