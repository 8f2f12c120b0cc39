"""Scenarios of the thesis's blind tests (Ch. 6), built from their published facts.

Test I (local defects): 8-car EMU, Table 6.1 defective wheels, 10-50 km/h x 4 runs with
different noise seeds.  Test II (polygons): wheels 9, 10 and 12 with 20th-order polygons at
18/26/20 dB, 11 passes at 19-22 km/h (the thesis sampled test II at 1 kHz: sampling rates
belong to the layout, not to the scenario).

    python -m interrogator_sim.thesis test1 OUT_DIR [--speeds 10,50 --runs 4 --kind rounded]
    python -m interrogator_sim.thesis test2 OUT_DIR [--passes 11]

write one interchange folder per run (thesis_test1_<speed>kmh_run<k>, thesis_test2_pass<nn>).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from interrogator_sim.scenario import Scenario, load_scenario

TEST1_SPEEDS_KMH = (10, 20, 30, 40, 50)
TEST1_RUNS = 4
# Table 6.1: wheelset/side -> flat depths (mm); side as printed in the table.
TEST1_DEFECTS = {"1/right": (0.353, 0.195), "6/right": (0.062, 0.056),
                 "24/right": (0.191, 0.176), "27/left": (0.207, 0.294, 0.125, 0.057)}
# Fig. 6.8: two WS27-L anomalies 0.09 s apart at 50 km/h, about 156 deg apart on the tread.
WS27_SECOND_DEFECT_DEG = 156.0
TEST2_POLYGONS = {"9": 18.0, "10": 26.0, "12": 20.0}
TEST2_PASSES = 11


def _flat_positions(seed: int, key: str, n: int) -> list[float]:
    """Tread positions of a wheel's flats: fixed per wheel (not per run), spread apart."""
    rng = np.random.default_rng([seed, int(key.split("/")[0])])
    if key == "27/left":
        # Fig. 6.8 fixes the spacing of the first two; the other two sit in the remaining arc.
        base = float(rng.uniform(0, 360))
        second = base + WS27_SECOND_DEFECT_DEG
        return [round(p % 360, 1) for p in (base, second, second + 70.0, second + 130.0)]
    start = float(rng.uniform(0, 360))
    return [round((start + i * 360.0 / n + float(rng.uniform(-20, 20))) % 360, 1) for i in range(n)]


def thesis_test1_scenario(speed_kmh: float, run: int, kind: str = "fresh",
                          direction: str = "+x") -> Scenario:
    """Blind test I: one passage of the 8-car EMU with the Table 6.1 defective wheels.

    Parameters
    ----------
    speed_kmh : float
        Constant speed, km/h (the thesis used 10, 20, 30, 40, 50).
    run : int
        Run number 1..; selects the noise seed (the wheels stay the same).
    kind : {"fresh", "rounded"}
        Depth relation of all flats (the thesis does not say which).
    """
    wheels = {}
    for key, depths in TEST1_DEFECTS.items():
        positions = _flat_positions(61, key, len(depths))
        wheels[key] = {"flats": [{"depth_mm": d, "kind": kind, "position_deg": p}
                                 for d, p in zip(depths, positions)]}
    return load_scenario({
        "schema": "trackside.scenario/1", "seed": 1000 + 10 * int(speed_kmh) + run,
        "quiet_before_s": 1.0, "quiet_after_s": 1.0,
        "trains": [{"consist": "emu8", "speed_kmh": speed_kmh, "direction": direction,
                    "gap_before_s": 0.0, "train_id": f"EMU-T1-{int(speed_kmh)}-{run}",
                    "wheels": wheels}]})


def _background_roughness(rng: np.random.Generator) -> list[dict]:
    """Healthy-wheel polygon spectrum (an assumption; the thesis shows it only graphically):
    order 1 (eccentricity) at 10-20 dB, orders 2-40 at -5..8 dB, random phases."""
    levels = np.concatenate([rng.uniform(10, 20, 1), rng.uniform(-5, 8, 39)])
    phases = rng.uniform(0, 360, 40)
    return [{"order": n + 1, "level_db": round(float(levels[n]), 1),
             "phase_deg": round(float(phases[n]), 1) % 360} for n in range(40)]


def thesis_test2_scenario(pass_index: int, background: bool = True) -> Scenario:
    """Blind test II: pass ``pass_index`` (0..10) at 19-22 km/h, polygonal wheels 9, 10, 12.

    The polygon sits on the right wheel in the direction of travel on every pass (the
    thesis's south-side rail for its direction).  Every wheel's rotation phase changes per
    pass; with ``background`` every wheel also carries a healthy roughness spectrum.
    """
    speeds = np.linspace(19.0, 22.0, TEST2_PASSES)
    np.random.default_rng(7).shuffle(speeds)
    rng = np.random.default_rng([7, pass_index])
    wheels: dict[str, dict] = {}
    if background:
        for axle in range(1, 33):
            for side in ("left", "right"):
                wheels[f"{axle}/{side}"] = {"polygon": _background_roughness(rng)}
    for axle, level in TEST2_POLYGONS.items():
        key = f"{axle}/right"
        others = [p for p in wheels.get(key, {}).get("polygon", []) if p["order"] != 20]
        wheels[key] = {"polygon": others + [{"order": 20, "level_db": level,
                                              "phase_deg": round(float(rng.uniform(0, 360)), 1) % 360}]}
    return load_scenario({
        "schema": "trackside.scenario/1", "seed": 2000 + pass_index,
        "quiet_before_s": 1.0, "quiet_after_s": 1.0,
        "trains": [{"consist": "emu8", "speed_kmh": round(float(speeds[pass_index]), 2),
                    "gap_before_s": 0.0, "train_id": f"EMU-T2-{pass_index + 1}",
                    "wheels": wheels}]})


def main(argv: list[str] | None = None) -> int:
    from interrogator_sim.recording import write_recording
    from schemas.layout import default_layout

    parser = argparse.ArgumentParser(prog="python -m interrogator_sim.thesis",
                                     description="write the thesis blind-test recordings")
    parser.add_argument("test", choices=["test1", "test2"])
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("--kind", choices=["fresh", "rounded"], default="fresh",
                        help="test1: depth relation of the flats")
    parser.add_argument("--speeds", default=",".join(map(str, TEST1_SPEEDS_KMH)),
                        help="test1: comma-separated km/h")
    parser.add_argument("--runs", type=int, default=TEST1_RUNS, help="test1: runs per speed")
    parser.add_argument("--passes", type=int, default=TEST2_PASSES, help="test2: passes")
    args = parser.parse_args(argv)
    layout = default_layout()
    if args.test == "test1":
        speeds = [int(v) for v in args.speeds.split(",")]
        jobs = [(f"thesis_test1_{v}kmh_run{r}", thesis_test1_scenario(v, r, args.kind))
                for v in speeds for r in range(1, args.runs + 1)]
    else:
        jobs = [(f"thesis_test2_pass{i + 1:02d}", thesis_test2_scenario(i))
                for i in range(min(args.passes, TEST2_PASSES))]
    for name, scenario in jobs:
        write_recording(scenario, layout, args.out_dir / name)
        print(name, file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
