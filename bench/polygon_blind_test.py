"""Thesis blind test II (sim -> segmentation -> polygon detector), beside thesis Table 6.3.

    .venv/bin/python bench/polygon_blind_test.py                 # the 11 passes at 19-22 km/h
    .venv/bin/python bench/polygon_blind_test.py --speed 60      # same wheels, 11 passes at 60 km/h
    .venv/bin/python bench/polygon_blind_test.py --random 6 --speed 120   # random orders 5-30, 18-26 dB

The site state is carried from pass to pass, as at a real site.  A polygonal wheel counts
as found on a pass when it is detected with order within +-1 and level within +-3 dB; every
detection on another wheel is a false polygon verdict.  The per-channel printout puts the
thesis-style PI of the rosette, vertical and rail-base channels beside Table 6.3, and the
wheel-force channel (which makes the verdict) under it.
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from polygon_harness import simulate, truth_of  # noqa: E402

from interrogator_sim import load_scenario  # noqa: E402
from interrogator_sim.thesis import TEST2_PASSES, thesis_test2_scenario  # noqa: E402
from pipeline.polygon import PolygonParams, detect_polygons  # noqa: E402
from schemas.layout import default_layout  # noqa: E402

# Thesis Table 6.3 (notes section 5.2): channel -> wheel -> (orders flagged, PI x 1e3).
TABLE_6_3 = {
    "rosette": {9: "-", 10: "19&20: 0.77&0.80", 12: "-"},
    "vertical S1": {9: "-", 10: "19&20: 4.2&3.9", 12: "-"},
    "vertical S2": {9: "-", 10: "19&20: 1.5&1.7", 12: "-"},
    "SBL1": {9: "19&20: 2.5&2.5", 10: "19&20: 6.4&6.6", 12: "18&19&20: 2.9&3.3&2.8"},
    "SBL2": {9: "-", 10: "17&18&21: 3.7&3.4&3.5", 12: "19: 2.4"},
    "SBL3": {9: "19&20: 2.4&2.4", 10: "17&18&21: 3.8&3.7&3.9", 12: "-"},
    "SBL4": {9: "20&21: 2.1&2.2", 10: "19&20&21: 2.8&2.9&2.6", 12: "19&20: 2.3&2.0"},
    "SBL5": {9: "-", 10: "19&20: 5.3&5.3", 12: "19&20: 2.8&2.7"},
}


def thesis_scenarios(speed_kmh: float | None) -> list[dict]:
    out = []
    for i in range(TEST2_PASSES):
        data = thesis_test2_scenario(i).model_dump(by_alias=True)
        if speed_kmh is not None:
            data["trains"][0]["speed_kmh"] = speed_kmh
        out.append(data)
    return out


def random_scenarios(n: int, speed_kmh: float | None) -> list[dict]:
    out = []
    for i in range(n):
        rng = np.random.default_rng([31, i])
        axles = rng.choice(np.arange(1, 33), size=4, replace=False)
        wheels = {f"{int(a)}/{rng.choice(['left', 'right'])}": {"polygon": [{
            "order": int(rng.integers(5, 31)), "level_db": round(float(rng.uniform(18, 26)), 1),
            "phase_deg": round(float(rng.uniform(0, 360)), 1)}]} for a in axles}
        speed = speed_kmh if speed_kmh is not None else round(float(rng.uniform(20, 120)), 1)
        out.append({"schema": "trackside.scenario/1", "seed": 7000 + i, "quiet_before_s": 1.0,
                    "quiet_after_s": 1.0, "trains": [{"consist": "emu8", "speed_kmh": speed,
                                                      "gap_before_s": 0.0, "wheels": wheels}]})
    return out


def channel_label(layout_name: str, name: str, bay_ids: list[str]) -> str:
    if layout_name == "rosette":
        return "rosette"
    if layout_name == "vertical":
        return "vertical S1" if name.startswith(("SWV1", "NWV1")) else "vertical S2"
    return f"SBL{bay_ids.index(name) + 1}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--speed", type=float, default=None, help="fixed speed for every pass, km/h")
    parser.add_argument("--random", type=int, default=0, help="run N randomised scenarios instead")
    args = parser.parse_args(argv)
    layout = default_layout()
    params = PolygonParams()
    scenarios = random_scenarios(args.random, args.speed) if args.random else thesis_scenarios(args.speed)
    state = None
    found = defaultdict(int)  # (run key) -> passes found
    present = defaultdict(int)
    errors: dict[str, list] = defaultdict(list)
    false_wheels = healthy_wheels = insufficient = 0
    table = defaultdict(lambda: defaultdict(list))  # label -> wheel -> [(orders, pi)]
    forces = defaultdict(list)  # wheel -> [(orders, level dB)] of the wheel-force channel that decides
    for run, data in enumerate(scenarios):
        for sp in simulate(load_scenario(data), layout):
            results, state = detect_polygons(layout, sp.passage, sp.windows, params, state)
            truth = truth_of(sp.truth)
            speed = sp.passage.axles[0].speed_kmh if sp.passage.axles else float("nan")
            for key, result in sorted(results.items()):
                harmonics = truth.get(key, [])
                verdict = result.polygon
                insufficient += verdict.status == "insufficient_data"
                if not harmonics:
                    healthy_wheels += 1
                    if verdict.detected:
                        false_wheels += 1
                        print(f"  run {run + 1}: false polygon verdict on axle {key[0]} {key[1]}: "
                              f"order {verdict.order}, {verdict.reason}")
                    continue
                true = harmonics[0]
                tag = f"axle {key[0]} {key[1]}" if args.random else f"wheel {key[0]}"
                label = f"{tag} (order {true.order}, {true.level_db:g} dB)" if not args.random else "all"
                present[label] += 1
                ok = (verdict.detected and abs(verdict.order - true.order) <= 1 and verdict.level_db is not None
                      and abs(verdict.level_db - true.level_db) <= 3)
                found[label] += ok
                errors[label].append((verdict.detected, verdict.order, None if verdict.level_db is None
                                      else round(verdict.level_db - true.level_db, 1)))
                if not args.random:
                    force = result.spectrum["wheel_force"]
                    if force is not None:
                        near = [h for h in force["flagged_orders"] if abs(h - true.order) <= 3]
                        forces[key[0]].append((near, [force["level_db"][h - 1] for h in near]))
                    for layout_name, channels in result.spectrum["layouts"].items():
                        bay = [n for n in channels] if layout_name == "rail_base" else []
                        for name, d in channels.items():
                            near = [h for h in d["flagged_orders"] if abs(h - true.order) <= 3]
                            table[channel_label(layout_name, name, bay)][key[0]].append(
                                (near, [d["pi"][h - 1] for h in near]))
            print(f"run {run + 1}: {speed:.1f} km/h, {len(results)} wheels", file=sys.stderr)

    print("\nPolygonal wheels: found (order +-1, level +-3 dB) on how many passes")
    for label in sorted(present):
        detail = ", ".join(f"{'det' if d else 'miss'} o={o} dL={e}" for d, o, e in errors[label])
        print(f"  {label}: {found[label]}/{present[label]}   [{detail}]")
    if not args.random:
        print("\nPer channel (this run: passes flagged within +-3 orders of 20, flagged orders, median PI x 1e3)"
              "  |  thesis Table 6.3")
        for label, thesis in TABLE_6_3.items():
            for wheel in (9, 10, 12):
                runs = table[label][wheel]
                flagged = [r for r in runs if r[0]]
                orders = sorted({h for r in flagged for h in r[0]})
                pis = [p for r in flagged for p in r[1] if p is not None]
                ours = (f"{len(flagged)}/{len(runs)} passes, orders {orders}, PI {np.median(pis) * 1e3:.2f}"
                        if flagged else f"0/{len(runs)} passes")
                print(f"  {label:12s} wheel {wheel:2d}: {ours:55s} | {thesis[wheel]}")
        print("Wheel force (the deciding channel; not in the thesis): passes flagged, orders, median level")
        for wheel in (9, 10, 12):
            flagged = [r for r in forces[wheel] if r[0]]
            orders = sorted({h for r in flagged for h in r[0]})
            levels = [v for r in flagged for v in r[1] if v is not None]
            summary = (f"{len(flagged)}/{len(forces[wheel])} passes, orders {orders}, {np.median(levels):.1f} dB"
                       if flagged else f"0/{len(forces[wheel])} passes")
            print(f"  wheel force  wheel {wheel:2d}: {summary}")
    print(f"\nFalse polygon verdicts: {false_wheels} of {healthy_wheels} healthy wheels "
          f"({100 * false_wheels / max(healthy_wheels, 1):.2f} %); insufficient_data verdicts: {insufficient}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
