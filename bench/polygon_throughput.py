"""Polygon detector throughput on one core: an 8-car EMU passage (thesis test II, pass 1).

Prints the passage's duration, the time the detector takes for all orders, gratings and
wheels (best of several runs), and their ratio (real-time factor).

    OMP_NUM_THREADS=1 .venv/bin/python bench/polygon_throughput.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core, as the requirement says

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from polygon_harness import simulate  # noqa: E402

from interrogator_sim.thesis import thesis_test2_scenario  # noqa: E402
from pipeline.polygon import PolygonParams, detect_polygons  # noqa: E402
from schemas.layout import default_layout  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args(argv)
    layout = default_layout()
    sp = simulate(thesis_test2_scenario(0), layout)[0]
    duration = sp.passage.t_end_s - sp.passage.t_start_s
    params = PolygonParams()
    timings = []
    for _ in range(args.repeat):
        started = time.process_time()
        detect_polygons(layout, sp.passage, sp.windows, params, None)
        timings.append(time.process_time() - started)
    best = min(timings)
    print(f"passage: {len(sp.windows)} wheels, {duration:.1f} s of data at "
          f"{sp.passage.axles[0].speed_kmh:.1f} km/h")
    print(f"detect_polygons (orders 1..{params.max_order}; wheel force from 21 foot gratings and 8 layout "
          f"channels per rail): best {best * 1e3:.0f} ms "
          f"of {args.repeat} (CPU time), median {sorted(timings)[len(timings) // 2] * 1e3:.0f} ms")
    print(f"real-time factor: {duration / best:.0f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
