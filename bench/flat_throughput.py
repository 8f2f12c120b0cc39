"""Throughput of ``detect_flats`` on one 8-car passage, as a multiple of real time.

Simulates and segments one thesis test I passage (8-car EMU, 64 wheels, four of them
flat) per speed, then times ``detect_flats`` alone (CPU time of this process, best of
``--repeat``) and prints passage duration / detection time.  Run it on an otherwise idle
core: the figure is a ratio measured in one run, not a promise.

    .venv/bin/python bench/flat_throughput.py                 # 10 and 50 km/h
    .venv/bin/python bench/flat_throughput.py --speeds 30 --repeat 5
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import simulate_and_segment  # noqa: E402

from interrogator_sim.thesis import thesis_test1_scenario  # noqa: E402
from pipeline.flat import FlatParams, detect_flats  # noqa: E402
from schemas.layout import default_layout  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--speeds", type=float, nargs="+", default=[10.0, 50.0])
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    warnings.simplefilter("ignore", UserWarning)
    layout = default_layout()
    params = FlatParams()
    for speed in args.speeds:
        passages, _ = simulate_and_segment(layout, thesis_test1_scenario(speed, 1))
        passage, windows = max(passages, key=lambda p: len(p[1]))
        _, state = detect_flats(layout, passage, windows, params, None)  # warm-up, learned state
        best = float("inf")
        for _ in range(args.repeat):
            start = time.process_time()
            detect_flats(layout, passage, windows, params, state)
            best = min(best, time.process_time() - start)
        duration = passage.t_end_s - passage.t_start_s
        print(f"{speed:g} km/h: {len(windows)} wheels, passage {duration:.1f} s, detection "
              f"{best * 1e3:.0f} ms CPU -> {duration / best:.0f}x real time")


if __name__ == "__main__":
    main()
