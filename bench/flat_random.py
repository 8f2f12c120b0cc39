"""Randomised benchmark of the flat detector, scored like thesis Table 6.2.

Draws trains from a seed: consist (metro6, freight4_empty, freight4_loaded with 8-24
wagons, emu8), speed 15-120 km/h, direction, 0-4 flats per train on distinct wheels
(fresh or rounded, 0.05-0.4 mm, random tread position) and, in some runs, one dead foot
grating.  Each train is simulated, segmented and judged by ``detect_flats`` in process
(site state carried from train to train, as a site would), and the wheel verdicts are
scored per speed band: false positives with and without the opposite wheels of defective
axles, false negatives, type I/II rates, accuracies; then the depth error of detected
defects >= 0.1 mm per flat kind.

    .venv/bin/python bench/flat_random.py                  # 16 trains, ~3 min on one core
    .venv/bin/python bench/flat_random.py --trains 40 --seed 2
    .venv/bin/python bench/flat_random.py --seed 2 --defects   # also each flat's depth estimate

Targets (issue 5): recall >= 99 % at >= 20 km/h; false alarms <= 0.3 % of healthy-wheel
tests, opposite wheels included; depth within 30 % for defects >= 0.1 mm.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from flat_blind_test import IN_ARRAY_M, score_run, table_rows  # noqa: E402
from harness import simulate_and_segment  # noqa: E402

from interrogator_sim.consists import CONSISTS  # noqa: E402
from pipeline.flat import FlatParams, detect_flats  # noqa: E402
from pipeline.flat.detector import unusable_gratings  # noqa: E402
from pipeline.flat.estimates import hit_impact_frequencies_hz  # noqa: E402
from pipeline.flat.wheel import prepare_wheels  # noqa: E402
from schemas.layout import default_layout  # noqa: E402

CONSIST_NAMES = ("metro6", "freight4_empty", "freight4_loaded", "emu8")
WAGONS = (8, 24)
SPEED_KMH = (15.0, 120.0)
SPEED_BANDS_KMH = ((15, 20), (20, 50), (50, 80), (80, 120.01))
DEAD_GRATING_FRACTION = 0.3


def random_train_scenario(seed: int, index: int, foot_ids: list[str]) -> tuple[dict, str | None]:
    """Scenario dict of random train ``index`` and the dead grating it has (or None)."""
    rng = np.random.default_rng([seed, index])
    consist = str(rng.choice(CONSIST_NAMES))
    wagons = int(rng.integers(WAGONS[0], WAGONS[1] + 1)) if consist.startswith("freight") else None
    data = CONSISTS[consist] if wagons is None else CONSISTS[consist].truncated(wagons)
    n_axles = len(data.axle_offsets_m())
    wheels = {}
    for slot in rng.choice(2 * n_axles, size=int(rng.integers(0, 5)), replace=False):
        key = f"{slot // 2 + 1}/{('left', 'right')[slot % 2]}"
        wheels[key] = {"flats": [{"depth_mm": round(float(rng.uniform(0.05, 0.4)), 3),
                                  "kind": str(rng.choice(["fresh", "rounded"])),
                                  "position_deg": round(float(rng.uniform(0, 360)), 1) % 360}]}
    dead = str(rng.choice(foot_ids)) if rng.random() < DEAD_GRATING_FRACTION else None
    scenario = {"schema": "trackside.scenario/1", "seed": int(rng.integers(2 ** 31)),
                "quiet_before_s": 1.0, "quiet_after_s": 1.0,
                "faults": {"dead_sensors": [dead] if dead else []},
                "trains": [{"consist": consist, "vehicles": wagons,
                            "speed_kmh": round(float(rng.uniform(*SPEED_KMH)), 1),
                            "direction": str(rng.choice(["+x", "-x"])), "gap_before_s": 0.5,
                            "wheels": wheels}]}
    return scenario, dead


def depth_errors_by_kind(results, truth, wheels=None, params=None) -> list[tuple[str, float, float, dict]]:
    """(kind, true depth mm, relative error, what the estimate saw) of every detected flat >= 0.1 mm.

    What it saw: the estimate (mm), the wheel's estimated static load (kN), and of the
    defect's strongest hit its place (m), largest anomaly (ue), the revolutions seen and,
    given the passage's prepared ``wheels`` (by key) and the ``params`` they were judged
    with, the RMS frequencies (Hz) of its impact pulse and of the pulse's slope.
    """
    out = []
    for axle in truth.axles:
        for wheel in axle.wheels:
            result = results.get((axle.index, wheel.side))
            for flat in wheel.flats:
                seen = [h for h in flat.hits if IN_ARRAY_M[0] <= h.x_m <= IN_ARRAY_M[1]]
                match = [(d, group) for d, group in (zip(result.flat.defects, result.evidence["defect_hits"])
                                                     if result else [])
                         if any(abs(d.t_hit_s - h.t_s) < 0.02 for h in seen)]
                if match and flat.depth_mm >= 0.1 and match[0][0].depth_mm is not None:
                    defect, group = match[0]
                    hits = result.evidence["hits"]
                    strongest = hits[max(group, key=lambda i: hits[i]["peak_ue"])]
                    frequencies = (hit_impact_frequencies_hz(wheels[(axle.index, wheel.side)], strongest["t_s"],
                                                             strongest["peak_ue_by_grating"], params)
                                   if wheels else (None, None))
                    out.append((flat.kind, flat.depth_mm, defect.depth_mm / flat.depth_mm - 1.0,
                                {"estimate_mm": defect.depth_mm, "static_kN": result.static_load_kN,
                                 "x_m": strongest["x_m"], "peak_ue": strongest["peak_ue"],
                                 "revolutions": len(group), "impact_hz": frequencies[0],
                                 "slope_hz": frequencies[1]}))
    return out


def print_defects(depth_errors, layout) -> None:
    """One line per detected flat >= 0.1 mm, worst depth error first, with the factors it depends on."""
    foot_x = np.array([s.x_m for s in layout.sensors if s.group == "foot"])
    sleepers = np.asarray(layout.sleepers_x_m)
    print(f"{'speed km/h':>10s} {'consist':>16s} {'kind':>8s} {'true mm':>8s} {'est. mm':>8s} {'error':>7s} "
          f"{'static kN':>9s} {'to grating m':>12s} {'to sleeper m':>12s} {'peak ue':>8s} {'revs':>4s} "
          f"{'pulse Hz':>8s} {'slope Hz':>8s}")
    for speed, consist, kind, depth, err, seen in sorted(depth_errors, key=lambda e: -abs(e[4])):
        static = f"{seen['static_kN']:.0f}" if seen["static_kN"] else "-"
        print(f"{speed:10.1f} {consist:>16s} {kind:>8s} {depth:8.3f} {seen['estimate_mm']:8.3f} {err:+7.0%} "
              f"{static:>9s} {np.min(np.abs(foot_x - seen['x_m'])):12.3f} "
              f"{np.min(np.abs(sleepers - seen['x_m'])):12.3f} {seen['peak_ue']:8.1f} {seen['revolutions']:4d} "
              + " ".join(f"{seen[k]:8.0f}" if seen[k] else f"{'-':>8s}" for k in ("impact_hz", "slope_hz")))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--trains", type=int, default=16)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--defects", action="store_true",
                        help="also print every detected flat's depth estimate and the factors it depends on")
    args = parser.parse_args()
    warnings.simplefilter("ignore", UserWarning)
    layout = default_layout()
    foot_ids = [s.id for s in layout.sensors if s.group == "foot"]
    params = FlatParams()
    state = None
    keys = ["tests", "defective", "healthy", "healthy opposite", "FP", "FP opposite", "FN",
            "not judged", "flats in array", "flats reported"]
    per_band = {band: dict.fromkeys(keys, 0) for band in SPEED_BANDS_KMH}
    depth_errors, seen_defects, skipped, alarms = [], [], [], []
    detect_s = passage_s = 0.0
    for index in range(args.trains):
        scenario, dead = random_train_scenario(args.seed, index, foot_ids)
        train = scenario["trains"][0]
        label = (f"train {index}: {train['consist']} x{train['vehicles'] or '-'} {train['speed_kmh']} km/h "
                 f"{train['direction']}, {len(train['wheels'])} flats, dead {dead}")
        passages, truths = simulate_and_segment(layout, scenario)
        if len(passages) != 1 or passages[0][0].axle_count != len(truths[0].axles):
            skipped.append(f"{label}: segmentation gave axle counts {[p.axle_count for p, _ in passages]} "
                           f"for {len(truths[0].axles)}")
            continue
        passage, windows = passages[0]
        start = time.process_time()
        results, state = detect_flats(layout, passage, windows, params, state)
        detect_s += time.process_time() - start
        passage_s += passage.t_end_s - passage.t_start_s
        band = next(b for b in SPEED_BANDS_KMH if b[0] <= train["speed_kmh"] < b[1])
        before = (per_band[band]["FP"], per_band[band]["FN"])
        score_run(results, truths[0], per_band[band], [])
        # The impact frequencies the depth estimate saw, from the wheels prepared again (printing only).
        prepared = ({w.key: w for w in prepare_wheels(layout, windows, unusable_gratings(layout, passage.sensor_health),
                                                      params)} if args.defects else None)
        defects = depth_errors_by_kind(results, truths[0], prepared, params)
        depth_errors += [(band,) + e[:3] for e in defects]
        seen_defects += [(train["speed_kmh"], train["consist"]) + e for e in defects]
        truth_wheels = {(a.index, w.side): w for a in truths[0].axles for w in a.wheels}
        for key, r in results.items():
            if r.flat.detected != bool(truth_wheels[key].flats):
                alarms.append(f"{label}: axle {key[0]} {key[1]} "
                              + (f"false alarm {[round(d.depth_mm, 3) for d in r.flat.defects]}"
                                 if r.flat.detected else
                                 f"missed {[(f.kind, f.depth_mm) for f in truth_wheels[key].flats]}"))
        print(f"{label}: FP +{per_band[band]['FP'] - before[0]} FN +{per_band[band]['FN'] - before[1]}",
              file=sys.stderr, flush=True)

    bands = {b: c for b, c in per_band.items() if c["tests"]}
    rows, columns = table_rows(bands)
    heads = [f"{lo:g}-{hi:.0f} km/h" for lo, hi in bands] + ["overall"]
    print(f"Flat randomised benchmark: {args.trains} trains, seed {args.seed}")
    print(f"{'':22s}" + "".join(f"{h:>14s}" for h in heads))
    for name, values in rows.items():
        print(f"{name:22s}" + "".join(f"{v:>14.1f}" if isinstance(v, float) else f"{v:>14d}" for v in values))
    print(f"{'tests (healthy/def.)':22s}" + "".join(f"{str(c['healthy']) + '/' + str(c['defective']):>14s}"
                                                  for c in columns))
    at_speed = [c for b, c in bands.items() if b[0] >= 20]
    defective = sum(c["defective"] for c in at_speed)
    missed = sum(c["FN"] for c in at_speed)
    total = columns[-1]
    print(f"recall >= 20 km/h: {1 - missed / defective:.1%} of {defective}" if defective else
          "recall >= 20 km/h: no defective wheels")
    print(f"false alarms: {total['FP'] / total['healthy']:.2%} of {total['healthy']} healthy-wheel tests "
          f"(opposite wheels included)")
    for kind in ("fresh", "rounded"):
        e = np.array([abs(err) for _, k, _, err in depth_errors if k == kind])
        if e.size:
            print(f"depth error, {kind} flats >= 0.1 mm ({e.size}): median {np.median(e):.0%}, "
                  f"within 30 %: {np.mean(e <= 0.3):.0%}")
    for band in bands:
        signed = [err for b, _, _, err in depth_errors if b == band]
        if signed:
            print(f"  {band[0]:g}-{band[1]:.0f} km/h: median signed depth error {np.median(signed):+.0%} "
                  f"({len(signed)})")
    if passage_s:
        print(f"detection: {detect_s:.1f} s CPU for {passage_s:.0f} s of passages = "
              f"{passage_s / detect_s:.0f}x real time")
    if args.defects:
        print_defects(seen_defects, layout)
    for line in alarms:
        print("wrong verdict:", line)
    for line in skipped:
        print("skipped:", line)


if __name__ == "__main__":
    main()
