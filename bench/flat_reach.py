"""Sweep one flat-detector parameter over the blind test and the randomised benchmark.

Simulates and segments thesis blind test I (5 speeds x 4 runs) and the randomised trains of
``bench/flat_random.py`` (seeds 1 and 2) once, keeps the windows in a pickle, then judges
every suite with ``detect_flats`` (site state carried within a suite) for each value and
prints FP / FN per suite and the random benchmark's false-alarm rate.  Used to choose the
smallest ``ringing_reach_m`` / ``echo_reach_m`` that keeps the figures (issue 5 targets:
blind test 0 FP / 0 FN, random false alarms <= 0.3 %).

    .venv/bin/python bench/flat_reach.py --param ringing_reach_m --values 1.5 2 3 4 6
    .venv/bin/python bench/flat_reach.py --cache /tmp/flat_reach.pkl ...   # reuse the simulation
    .venv/bin/python bench/flat_reach.py --param echo_reach_m --values 2 3 4 --set ringing_reach_m=3
"""

from __future__ import annotations

import argparse
import pickle
import sys
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from flat_blind_test import score_run  # noqa: E402
from flat_random import random_train_scenario  # noqa: E402
from harness import simulate_and_segment  # noqa: E402

from interrogator_sim.thesis import TEST1_RUNS, TEST1_SPEEDS_KMH, thesis_test1_scenario  # noqa: E402
from pipeline.flat import FlatParams, detect_flats  # noqa: E402
from schemas.layout import default_layout  # noqa: E402

RANDOM_SEEDS = (1, 2)
RANDOM_TRAINS = 16
COUNT_KEYS = ["tests", "defective", "healthy", "healthy opposite", "FP", "FP opposite", "FN",
              "not judged", "flats in array", "flats reported"]


def suites(layout) -> dict[str, list[tuple]]:
    """Suite name -> [(label, passage, windows, truth)], each simulated and segmented once."""
    out: dict[str, list[tuple]] = {"blind": []}
    for speed in TEST1_SPEEDS_KMH:
        for run in range(1, TEST1_RUNS + 1):
            out["blind"] += _cases(layout, thesis_test1_scenario(speed, run, "fresh"), f"{speed:g} km/h run {run}")
    foot_ids = [s.id for s in layout.sensors if s.group == "foot"]
    for seed in RANDOM_SEEDS:
        out[f"random seed {seed}"] = []
        for index in range(RANDOM_TRAINS):
            scenario, _ = random_train_scenario(seed, index, foot_ids)
            out[f"random seed {seed}"] += _cases(layout, scenario, f"train {index}")
    return out


def _cases(layout, scenario, label: str) -> list[tuple]:
    passages, truths = simulate_and_segment(layout, scenario)
    print(f"simulated {label}", file=sys.stderr, flush=True)
    if len(passages) != 1 or passages[0][0].axle_count != len(truths[0].axles):
        print(f"skipped {label}: segmentation gave {[p.axle_count for p, _ in passages]} axles", file=sys.stderr)
        return []
    return [(label, passages[0][0], passages[0][1], truths[0])]


def score_suite(layout, cases, params: FlatParams) -> tuple[dict, list[str]]:
    """Counts of one suite judged with ``params`` and its wrong verdicts."""
    counts, state, wrong = dict.fromkeys(COUNT_KEYS, 0), None, []
    for label, passage, windows, truth in cases:
        results, state = detect_flats(layout, passage, windows, params, state)
        score_run(results, truth, counts, [])
        flawed = {(a.index, w.side) for a in truth.axles for w in a.wheels if w.flats}
        wrong += [f"{label} axle {k[0]} {k[1]} {'FP' if r.flat.detected else 'FN'}"
                  for k, r in results.items() if r.flat.detected != (k in flawed)]
    return counts, wrong


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--param", required=True, help="FlatParams field to sweep")
    parser.add_argument("--values", type=float, nargs="+", required=True)
    parser.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                        help="other FlatParams fields held fixed (numbers)")
    parser.add_argument("--cache", type=Path, default=None, help="pickle of the simulated suites (made if missing)")
    args = parser.parse_args()
    warnings.simplefilter("ignore", UserWarning)
    layout = default_layout()
    fixed = {k: float(v) for k, v in (item.split("=", 1) for item in args.set)}
    if args.cache is not None and args.cache.exists():
        cases = pickle.loads(args.cache.read_bytes())
    else:
        cases = suites(layout)
        if args.cache is not None:
            args.cache.write_bytes(pickle.dumps(cases))
    for value in args.values:
        params = FlatParams(**fixed, **{args.param: value})
        cells, wrong = [], []
        for name, suite in cases.items():
            counts, bad = score_suite(layout, suite, params)
            cells.append(f"{name}: FP {counts['FP']} FN {counts['FN']} "
                         f"({counts['FP'] / max(counts['healthy'], 1):.2%} of {counts['healthy']} healthy)")
            wrong += [f"{name} {b}" for b in bad]
        print(f"{args.param} = {value:g}: " + "; ".join(cells), flush=True)
        for line in wrong:
            print("   wrong:", line, flush=True)


if __name__ == "__main__":
    main()
