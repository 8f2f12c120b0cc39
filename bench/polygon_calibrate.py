"""Derive the polygon level calibration from the simulator and write it into the package.

For each speed of a grid, five 8-car EMU passages each carry polygons of eight different
orders (one wheel per car, right side, 26 dB, otherwise round wheels) so that orders 3..40
are all covered while every order stays rare enough for the train's healthy median.  The
detector's wheel-force spectrum gives the PI excess ``sqrt(PI^2 - PI_ref^2)`` at the true
order; divided by the RMS roughness (10^(L/20) um) that is the gain the detector inverts.

    .venv/bin/python bench/polygon_calibrate.py [--speeds 15,20,...] [--out pipeline/polygon/calibration_data.py]
"""

from __future__ import annotations

import argparse
import pprint
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from polygon_harness import simulate, truth_of  # noqa: E402

from interrogator_sim import load_scenario  # noqa: E402
from pipeline.polygon import PolygonParams, detect_polygons  # noqa: E402
from pipeline.polygon.calibration import LevelCalibration  # noqa: E402
from schemas.layout import default_layout  # noqa: E402

SPEEDS_KMH = (15, 20, 30, 45, 60, 90, 120, 160)
LEVEL_DB = 26.0
TRAINS_PER_SPEED = 5
POLYGON_AXLES = (3, 7, 11, 15, 19, 23, 27, 31)
MAX_ORDER = 40
WHEEL_FORCE = "wheel_force"  # the calibrated channel class


def scenario(speed_kmh: float, train: int) -> dict:
    rng = np.random.default_rng([11, int(speed_kmh), train])
    wheels = {}
    for k, axle in enumerate(POLYGON_AXLES):
        order = 3 + train + TRAINS_PER_SPEED * k
        if order <= MAX_ORDER:
            wheels[f"{axle}/right"] = {"polygon": [{"order": order, "level_db": LEVEL_DB,
                                                    "phase_deg": round(float(rng.uniform(0, 360)), 1)}]}
    return {"schema": "trackside.scenario/1", "seed": 5000 + 10 * int(speed_kmh) + train,
            "quiet_before_s": 1.0, "quiet_after_s": 1.0,
            "trains": [{"consist": "emu8", "speed_kmh": float(speed_kmh), "gap_before_s": 0.0,
                        "wheels": wheels}]}


def excess(pi: list, ref: list, order: int) -> float | None:
    p, r = pi[order - 1], ref[order - 1]
    return None if p is None or r is None or p <= r else float(np.sqrt(p ** 2 - r ** 2))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--speeds", default=",".join(str(s) for s in SPEEDS_KMH))
    parser.add_argument("--out", type=Path,
                        default=Path(__file__).resolve().parents[1] / "pipeline/polygon/calibration_data.py")
    args = parser.parse_args(argv)
    speeds = [float(s) for s in args.speeds.split(",")]
    layout = default_layout()
    params = PolygonParams()
    gains: dict[tuple[int, float], list[float]] = defaultdict(list)
    rms_um = 10 ** (LEVEL_DB / 20)
    started = time.time()
    for speed in speeds:
        for train in range(TRAINS_PER_SPEED):
            for sp in simulate(load_scenario(scenario(speed, train)), layout):
                results, _ = detect_polygons(layout, sp.passage, sp.windows, params, None)
                for key, harmonics in truth_of(sp.truth).items():
                    force = results[key].spectrum["wheel_force"] if key in results else None
                    if not harmonics or force is None:
                        continue
                    order = harmonics[0].order
                    value = excess(force["pi"], force["reference_pi"], order)
                    if value:
                        gains[(order, speed)].append(value / rms_um)
        print(f"{speed:5.0f} km/h done ({time.time() - started:.0f} s)", file=sys.stderr)
    orders = list(range(1, MAX_ORDER + 1))
    table = {WHEEL_FORCE: [[round(float(np.log10(np.median(gains[(h, v)]))), 4) if gains.get((h, v)) else None
                            for h in orders] for v in speeds]}
    calibration = LevelCalibration(
        version=f"bench/polygon_calibrate.py: emu8, {LEVEL_DB:g} dB, {TRAINS_PER_SPEED} trains per speed, "
                f"speeds {','.join(f'{v:g}' for v in speeds)} km/h",
        speeds_kmh=speeds, orders=orders, log10_gain=table)
    text = ('"""Level calibration table (written by bench/polygon_calibrate.py; do not edit by hand)."""\n\n'
            "CALIBRATION = " + pprint.pformat(calibration.model_dump(), width=110, compact=True) + "\n")
    args.out.write_text(text)
    print(f"wrote {args.out} in {time.time() - started:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
