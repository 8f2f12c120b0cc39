"""Fit the flat detector's calibration to simulated flats of known size.

Simulates single vehicles (an EMU car, a metro car, an empty and a loaded freight wagon:
static wheel loads 25-120 kN) with fresh and rounded flats of 0.1-0.35 mm at 10-120 km/h
at random tread positions (so the impacts fall anywhere between gratings and sleepers),
runs them through the simulator, the segmentation and ``detect_flats`` with the current
parameters, and fits

* ``influence_peak_ue_per_kN``: crossing strain / true static wheel load per grating
  distance from the nearest sleeper;
* ``depth_coefficients``, ``depth_quadratic_coefficients``, ``depth_speed_cubic_coefficient``,
  ``depth_load_exponent``, ``depth_load_speed_coefficient``:
  ln d = c0 + c1 ln A* + q1 (ln A*)^2 + c2 ln v + q2 (ln v)^2 + q3 (ln v)^3
  + (c3 + c4 ln v) ln(P / P_ref)
  (A* = the strongest revolution's anomaly at the impact point,
  :func:`pipeline.flat.estimates.impact_amplitude_ue`; v in m/s; P the estimated static
  wheel load) by robust least squares on the detected defects of both kinds together; the
  error per kind and per speed band is printed, and a 4-fold cross-validated figure;
* ``impact_coefficients``: P_max - P_static = k0 + k1 A (kN, A the hit's largest anomaly)
  against the simulator's peak hit force, on fresh flats at <= 50 km/h.

The scenario seeds (900 + run) and tread positions (generator seed 11) are disjoint from
the benchmarks' (bench/flat_random.py, bench/flat_blind_test.py).  It prints the values to
paste into ``pipeline/flat/params.py`` and the fit errors.

    .venv/bin/python bench/flat_calibrate.py            # ~5 min on one core
    .venv/bin/python bench/flat_calibrate.py --save features.npz
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np
import scipy.optimize

sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import simulate_and_segment  # noqa: E402

from pipeline.flat import FlatParams, detect_flats  # noqa: E402
from pipeline.flat.estimates import impact_amplitude_ue  # noqa: E402
from pipeline.flat.wheel import influence_peak, sleeper_offsets  # noqa: E402
from schemas.layout import default_layout  # noqa: E402

DEPTHS_MM = (0.1, 0.15, 0.2, 0.25, 0.3, 0.35)
SPEEDS_KMH = (10, 15, 20, 25, 35, 50, 65, 85, 105, 120)
VEHICLES = ("emu8", "metro6", "freight4_empty", "freight4_loaded")
FLAT_WHEELS = ("1/left", "2/right", "3/right", "4/left")
SPEED_BANDS_KMH = ((0, 20), (20, 50), (50, 80), (80, 121))
COLUMNS = ["depth_mm", "speed_mps", "peak_ue", "amplitude_ue", "peak_force_kN", "static_kN",
           "estimated_static_kN", "rounded"]


def simulated_features(layout, params: FlatParams) -> tuple[np.ndarray, list[tuple[float, float]]]:
    """Per detected defect the ``COLUMNS``, shape (n, 8); and (sleeper offset m, ue/kN) per crossing."""
    rng = np.random.default_rng(11)
    foot = [s for s in layout.sensors if s.group == "foot"]
    foot_ids, foot_x = [s.id for s in foot], np.array([s.x_m for s in foot])
    jobs = [(c, v, k, d) for c in VEHICLES for v in SPEEDS_KMH for k in ("fresh", "rounded") for d in DEPTHS_MM]
    features, loads = [], []
    for n, start in enumerate(range(0, len(jobs), len(FLAT_WHEELS))):
        batch = jobs[start:start + len(FLAT_WHEELS)]
        consist, speed = batch[0][:2]
        wheels = {key: {"flats": [{"depth_mm": d, "kind": k, "position_deg": float(rng.uniform(0, 360))}]}
                  for key, (c, v, k, d) in zip(FLAT_WHEELS, batch) if (c, v) == (consist, speed)}
        data = {"schema": "trackside.scenario/1", "seed": 900 + n, "quiet_before_s": 1.0,
                "quiet_after_s": 1.0,
                "trains": [{"consist": consist, "vehicles": 1, "speed_kmh": speed,
                            "gap_before_s": 0.5, "wheels": wheels}]}
        passages, truths = simulate_and_segment(layout, data)
        if len(passages) != 1 or passages[0][0].axle_count != len(truths[0].axles):
            print(f"skipped run {n}: segmentation gave axle counts {[p.axle_count for p, _ in passages]} "
                  f"for {len(truths[0].axles)}")
            continue
        (passage, windows), truth = passages[0], truths[0]
        results, _ = detect_flats(layout, passage, windows, params, None)
        by_wheel = {(a.index, w.side): w for a in truth.axles for w in a.wheels}
        for key, result in results.items():
            true_wheel = by_wheel[key]
            for gid, load in result.evidence["crossing_loads_kN"].items():
                offset = float(sleeper_offsets(np.array([foot_x[foot_ids.index(gid)]]), layout.sleepers_x_m)[0])
                strain = load * float(influence_peak(np.array([offset]), params)[0])
                loads.append((round(offset, 3), strain / true_wheel.static_load_kN))
            if not true_wheel.flats:
                continue
            flat = true_wheel.flats[0]
            hits = result.evidence["hits"]
            for defect, group in zip(result.flat.defects, result.evidence["defect_hits"]):
                strongest = hits[max(group, key=lambda i: hits[i]["peak_ue"])]
                truth_hit = min(flat.hits, key=lambda h: abs(h.t_s - strongest["t_s"]))
                if abs(truth_hit.t_s - strongest["t_s"]) > 0.05:
                    continue
                amplitude = impact_amplitude_ue(strongest["peak_ue_by_grating"], foot_ids, foot_x,
                                                strongest["x_m"], params)
                features.append((flat.depth_mm, speed / 3.6, strongest["peak_ue"], amplitude,
                                 truth_hit.peak_force_kN, true_wheel.static_load_kN,
                                 result.static_load_kN or np.nan, flat.kind == "rounded"))
        print(f"run {n}: {consist} {speed} km/h, {len(features)} defects so far", flush=True)
    return np.array(features, dtype=float), loads


def depth_design(amplitude: np.ndarray, speed: np.ndarray, load: np.ndarray, params: FlatParams) -> np.ndarray:
    """Columns [1, ln A*, (ln A*)^2, ln v, (ln v)^2, (ln v)^3, ln(P/P_ref), ln(P/P_ref) ln v] of the depth model.

    Shape (n, 8).
    """
    log_a, log_v = np.log(amplitude), np.log(speed)
    log_load = np.log(load / params.depth_reference_load_kN)
    return np.column_stack([np.ones_like(log_a), log_a, log_a ** 2, log_v, log_v ** 2, log_v ** 3,
                            log_load, log_load * log_v])


def robust_fit(design: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Coefficients of target ~ design, soft L1 at 0.1 (10 % in a log).

    A few hits whose peak is dominated by ringing or lost contact would otherwise drag the fit.
    """
    return scipy.optimize.least_squares(lambda c: design @ c - target, np.zeros(design.shape[1]),
                                        loss="soft_l1", f_scale=0.1).x


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--save", type=Path, help="also write the fitted features to this .npz file")
    parser.add_argument("--load", type=Path, help="fit features saved by --save instead of simulating")
    args = parser.parse_args()
    warnings.simplefilter("ignore", UserWarning)
    params = FlatParams()
    if args.load:
        f = np.load(args.load)["features"]
    else:
        f, loads = simulated_features(default_layout(), params)
        offsets = sorted({o for o, _ in loads})
        table = [(o, round(float(np.median([g for oo, g in loads if oo == o])), 3)) for o in offsets]
        print("influence_peak_ue_per_kN =", table)
    if args.save:
        np.savez(args.save, features=f, columns=COLUMNS)
    depth, speed, peak, amplitude, force, static, estimated_static, rounded = f.T
    load = np.where(np.isfinite(estimated_static), estimated_static, params.depth_reference_load_kN)
    design = depth_design(amplitude, speed, load, params)
    coef = robust_fit(design, np.log(depth))
    rel = np.exp(design @ coef) / depth - 1
    print("depth_coefficients =", tuple(round(float(c), 4) for c in coef[[0, 1, 3]]))
    print("depth_quadratic_coefficients =", tuple(round(float(c), 4) for c in coef[[2, 4]]))
    print("depth_speed_cubic_coefficient =", round(float(coef[5]), 4))
    print("depth_load_exponent =", round(float(coef[6]), 4))
    print("depth_load_speed_coefficient =", round(float(coef[7]), 4))
    log_a = np.log(np.geomspace(3.0, 300.0, 50))
    slope = coef[1] + 2 * coef[2] * log_a
    print(f"  d ln d / d ln A* over 3-300 ue: {slope.min():.3f}..{slope.max():.3f}"
          + ("" if slope.min() > 0 else "  NOT MONOTONIC: do not use"))
    print(f"  depth error: median |rel| {np.median(np.abs(rel)):.1%}, within 30 % {np.mean(np.abs(rel) <= 0.3):.0%} "
          f"over {len(depth)} defects")
    folds = np.arange(len(depth)) % 4
    held_out = np.empty_like(rel)
    for k in range(4):
        train = folds != k
        held_out[~train] = np.exp(design[~train] @ robust_fit(design[train], np.log(depth[train]))) / depth[~train] - 1
    print(f"  4-fold cross-validated: within 30 % {np.mean(np.abs(held_out) <= 0.3):.0%}")
    for name, sel in (("fresh", rounded == 0), ("rounded", rounded == 1)):
        print(f"  {name}: median signed error {np.median(rel[sel]):+.1%}, within 30 % "
              f"{np.mean(np.abs(rel[sel]) <= 0.3):.0%} ({sel.sum()})")
    for lo, hi in SPEED_BANDS_KMH:
        sel = (speed * 3.6 >= lo) & (speed * 3.6 < hi)
        print(f"  {lo}-{hi} km/h: median signed error {np.median(rel[sel]):+.1%}, within 30 % "
              f"{np.mean(np.abs(rel[sel]) <= 0.3):.0%} ({sel.sum()})")
    for d in DEPTHS_MM:
        sel = np.isclose(depth, d)
        print(f"  {d:.2f} mm: median signed error {np.median(rel[sel]):+.1%} ({sel.sum()})")
    # The impact model's documented basis: fresh flats at the blind test's speeds.
    basis = (rounded == 0) & (speed * 3.6 <= 50)
    impact_design = np.column_stack([np.ones_like(peak), peak])[basis]
    increment = (force - static)[basis]
    k, *_ = np.linalg.lstsq(impact_design, increment, rcond=None)
    impact_err = impact_design @ k - increment
    print("impact_coefficients (fresh flats <= 50 km/h) =", tuple(round(float(c), 3) for c in k))
    print(f"  impact error: RMS {np.sqrt(np.mean(impact_err ** 2)):.1f} kN "
          f"(true increments {np.min(increment):.0f}..{np.max(increment):.0f} kN)")


if __name__ == "__main__":
    main()
