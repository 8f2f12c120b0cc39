"""Thesis blind test I for the flat detector, scored like thesis Table 6.2.

Simulates the 8-car EMU of test I (Table 6.1 defective wheels) at 10-50 km/h, 4 runs per
speed, segments each run and judges it with ``detect_flats`` (the site state carried from
run to run, as a site would), then prints per speed: false positives with and without the
opposite wheels of defective axles, false negatives, type I/II rates and accuracies, beside
the thesis's own numbers, plus the depth error of the detected defects.

    .venv/bin/python bench/flat_blind_test.py                 # 20 runs, ~5 min
    .venv/bin/python bench/flat_blind_test.py --runs 1        # one run per speed
    .venv/bin/python bench/flat_blind_test.py --seed-offset 100   # other noise than tuned on

Scoring follows the thesis: one test = one wheel in one run; the opposite wheel of a
defective wheel is healthy; "excl." leaves those opposite wheels out.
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

from interrogator_sim.thesis import TEST1_RUNS, TEST1_SPEEDS_KMH, thesis_test1_scenario  # noqa: E402
from pipeline.flat import FlatParams, detect_flats  # noqa: E402
from schemas.layout import default_layout  # noqa: E402

# Thesis Table 6.2 (seed-flat-model.md §5.3), per speed 10..50 km/h and overall.
THESIS = {
    "FP": (0, 5, 9, 9, 11, 34), "FP excl. opposite": (0, 2, 2, 2, 3, 9), "FN": (10, 2, 0, 0, 0, 12),
    "Type I rate 1 (%)": (0, 2.1, 3.8, 3.8, 4.6, 2.8), "Type I rate 2 (%)": (0, 0.9, 0.9, 0.9, 1.3, 0.8),
    "Type II rate (%)": (62.5, 12.5, 0, 0, 0, 15), "Accuracy 1 (%)": (96.1, 97.3, 96.5, 96.5, 95.7, 96.4),
    "Accuracy 2 (%)": (95.8, 98.3, 99.2, 99.2, 98.8, 98.3),
}
IN_ARRAY_M = (-0.45, 3.45)  # hits the gratings can see (own zone around the 0..3 m array)


def score_run(results, truth, counts, depth_errors):
    """Add one run's wheel verdicts to ``counts``; collect depth errors of matched defects."""
    wheels = {(a.index, w.side): w for a in truth.axles for w in a.wheels}
    for key, result in results.items():
        wheel = wheels[key]
        mate = wheels[(key[0], "right" if key[1] == "left" else "left")]
        defective = bool(wheel.flats)
        counts["tests"] += 1
        if result.flat.status != "judged":
            counts["not judged"] += 1
        if defective:
            counts["defective"] += 1
            counts["FN"] += not result.flat.detected
            for flat in wheel.flats:
                seen = [h for h in flat.hits if IN_ARRAY_M[0] <= h.x_m <= IN_ARRAY_M[1]]
                match = [d for d in result.flat.defects
                         if any(abs(d.t_hit_s - h.t_s) < 0.02 for h in seen)]
                counts["flats in array"] += bool(seen)
                counts["flats reported"] += bool(match)
                if match and flat.depth_mm >= 0.1 and match[0].depth_mm is not None:
                    depth_errors.append(match[0].depth_mm / flat.depth_mm - 1.0)
        else:
            opposite = bool(mate.flats)
            counts["healthy"] += 1
            counts["healthy opposite"] += opposite
            counts["FP"] += result.flat.detected
            counts["FP opposite"] += result.flat.detected and opposite


def table_rows(per_speed):
    """Rows of Table 6.2 from per-speed counts (last column: overall)."""
    columns = list(per_speed.values())
    total = {k: sum(c[k] for c in columns) for k in columns[0]}
    columns.append(total)

    def pct(a, b):
        return 100.0 * a / b if b else float("nan")

    rows = {name: [] for name in THESIS}
    for c in columns:
        fp_excl = c["FP"] - c["FP opposite"]
        healthy_excl = c["healthy"] - c["healthy opposite"]
        rows["FP"].append(c["FP"])
        rows["FP excl. opposite"].append(fp_excl)
        rows["FN"].append(c["FN"])
        rows["Type I rate 1 (%)"].append(pct(c["FP"], c["healthy"]))
        rows["Type I rate 2 (%)"].append(pct(fp_excl, healthy_excl))
        rows["Type II rate (%)"].append(pct(c["FN"], c["defective"]))
        rows["Accuracy 1 (%)"].append(pct(c["tests"] - c["FP"] - c["FN"], c["tests"]))
        rows["Accuracy 2 (%)"].append(pct(healthy_excl + c["defective"] - fp_excl - c["FN"],
                                          healthy_excl + c["defective"]))
    return rows, columns


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=TEST1_RUNS, help="runs per speed (thesis: 4)")
    parser.add_argument("--speeds", type=float, nargs="+", default=list(TEST1_SPEEDS_KMH))
    parser.add_argument("--kind", choices=["fresh", "rounded"], default="fresh")
    parser.add_argument("--seed-offset", type=int, default=0,
                        help="added to the scenarios' noise seeds (0 = the thesis scenarios as built)")
    args = parser.parse_args()
    warnings.simplefilter("ignore", UserWarning)
    layout = default_layout()
    params = FlatParams()
    state = None
    per_speed, depth_errors, skipped = {}, [], []
    detect_s = passage_s = 0.0
    for speed in args.speeds:
        counts = dict.fromkeys(["tests", "defective", "healthy", "healthy opposite", "FP", "FP opposite",
                                "FN", "not judged", "flats in array", "flats reported"], 0)
        for run in range(1, args.runs + 1):
            scenario = thesis_test1_scenario(speed, run, args.kind)
            if args.seed_offset:
                scenario = scenario.model_copy(update={"seed": scenario.seed + args.seed_offset})
            passages, truths = simulate_and_segment(layout, scenario)
            if len(passages) != 1 or passages[0][0].axle_count != len(truths[0].axles):
                skipped.append(f"{speed:g} km/h run {run}: segmentation gave {len(passages)} passages, "
                               f"axle counts {[p.axle_count for p, _ in passages]}")
                continue
            passage, windows = passages[0]
            start = time.process_time()
            results, state = detect_flats(layout, passage, windows, params, state)
            detect_s += time.process_time() - start
            passage_s += passage.t_end_s - passage.t_start_s
            score_run(results, truths[0], counts, depth_errors)
            print(f"{speed:g} km/h run {run}: FP {counts['FP']} FN {counts['FN']} so far", file=sys.stderr)
        per_speed[speed] = counts

    rows, columns = table_rows(per_speed)
    heads = [f"{s:g} km/h" for s in per_speed] + ["overall"]
    print(f"Flat blind test I ({args.kind} flats, {args.runs} runs per speed, seed offset {args.seed_offset}); "
          "ours / thesis Table 6.2")
    print(f"{'':22s}" + "".join(f"{h:>16s}" for h in heads))
    speed_index = [list(TEST1_SPEEDS_KMH).index(int(s)) if int(s) in TEST1_SPEEDS_KMH else None
                   for s in per_speed] + [5]
    for name, values in rows.items():
        cells = []
        for v, i in zip(values, speed_index):
            ours = f"{v:.1f}" if isinstance(v, float) else f"{v}"
            theirs = "-" if i is None or (i == 5 and len(per_speed) != 5) else f"{THESIS[name][i]:g}"
            cells.append(f"{ours + ' / ' + theirs:>16s}")
        print(f"{name:22s}" + "".join(cells))
    print(f"{'tests (healthy/defective)':22s}" + "".join(f"{str(c['healthy']) + '/' + str(c['defective']):>16s}"
                                                       for c in columns))
    total = columns[-1]
    print(f"distinct flats reported: {total['flats reported']} of {total['flats in array']} with a hit "
          f"under the array; wheels not judged: {total['not judged']}")
    if depth_errors:
        e = np.abs(np.array(depth_errors))
        print(f"depth error, defects >= 0.1 mm ({len(e)}): median {np.median(e):.0%}, 90th pct "
              f"{np.percentile(e, 90):.0%}, within 30 %: {np.mean(e <= 0.3):.0%} "
              f"({np.sum(e > 0.3)} outside; signed errors beyond 25 %: "
              f"{sorted(round(100 * x, 1) for x in depth_errors if abs(x) > 0.25)} %)")
    if passage_s:
        print(f"detection: {detect_s:.1f} s CPU for {passage_s:.0f} s of passages = "
              f"{passage_s / detect_s:.0f}x real time")
    for line in skipped:
        print("skipped:", line)


if __name__ == "__main__":
    main()
