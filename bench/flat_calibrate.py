"""Fit the flat detector's calibration to simulated flats of known size.

Simulates single vehicles (an EMU car, a metro car, an empty and a loaded freight wagon:
static wheel loads 25-120 kN) with fresh and rounded flats at random tread positions (so
the impacts fall anywhere between gratings and sleepers), runs them through the
simulator, the segmentation and ``detect_flats`` with the current parameters, and fits

* ``influence_peak_ue_per_kN``: crossing strain / true static wheel load per grating
  distance from the nearest sleeper;
* the depth model of :mod:`pipeline.flat.estimates` (``depth_coefficients``,
  ``depth_quadratic_coefficients``, ``depth_speed_cubic_coefficient``, ``depth_load_exponent``,
  ``depth_load_speed_coefficient``, ``depth_frequency_coefficients``,
  ``depth_slope_frequency_coefficients``, ``depth_sleeper_coefficient``):
  ln d = c0 + c1 ln A* + q1 (ln A*)^2 + c2 ln v + q2 (ln v)^2 + q3 (ln v)^3
  + (c3 + c4 ln v) ln(P / P_ref) + (f0 + f1 ln v + f2 (ln v)^2) ln(f / f_ref)
  + (g0 + g1 ln v) ln(g / f_ref) + s cos(2 pi x_s / p)
  (A* = the strongest revolution's anomaly at the impact point, f and g the RMS
  frequencies of its impact pulse and of the pulse's slope, x_s its distance from the
  nearest sleeper; v in m/s; P the wheel load as the gratings see it, its neighbours' share in,
  evidence "seen_load_kN") by robust least squares on the detected defects of both kinds together
  (the pooled relation), and again on each kind alone (``depth_fresh_coefficients``,
  ``depth_rounded_coefficients``);
* ``depth_kind_weights``: the logistic model of P(rounded) over ``KIND_TERMS``, by maximum
  likelihood (a small ridge) on the same defects;
* ``impact_coefficients``: P_max - P_static = k0 + k1 A (kN, A the hit's largest anomaly)
  against the simulator's peak hit force, on fresh flats at <= 50 km/h.

Calibration set: a grid (4 vehicles x 10 speeds 10-120 km/h x 2 kinds x 6 depths 0.1-0.35 mm,
scenario seeds 900 + run, tread positions from generator seed 11) and ``--random-runs``
vehicles of random kind, speed 10-120 km/h and depth 0.1-0.4 mm (seeds 5000 + run,
generator 21).  Hold-out: ``--holdout-runs`` more (seeds 7000 + run, generator 22).  All
disjoint from the benchmarks (bench/flat_random.py seeds 1-3, bench/flat_blind_test.py).

Printed: the residual of the pooled relation and of the by-kind relations (as the detector
takes them: the kind model's call, the pooled relation where a frequency is missing) against
candidate factors on the calibration set, the values to paste
into ``pipeline/flat/params.py``, the fit errors, a 4-fold cross-validated figure and the
hold-out figure per kind.

    .venv/bin/python bench/flat_calibrate.py            # ~10 min on one core
    .venv/bin/python bench/flat_calibrate.py --save features.npz
    .venv/bin/python bench/flat_calibrate.py --load features.npz
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np
import scipy.optimize
import scipy.special

sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import simulate_and_segment  # noqa: E402

from pipeline.flat import FlatParams, detect_flats  # noqa: E402
from pipeline.flat.detector import unusable_gratings  # noqa: E402
from pipeline.flat.estimates import (depth_terms, hit_impact_frequencies_hz, impact_amplitude_ue,  # noqa: E402
                                     kind_terms, model_logs, sleeper_cosine_at)
from pipeline.flat.wheel import influence_peak, prepare_wheels, sleeper_offsets  # noqa: E402
from schemas.layout import default_layout  # noqa: E402

DEPTHS_MM = (0.1, 0.15, 0.2, 0.25, 0.3, 0.35)
RANDOM_DEPTH_MM = (0.1, 0.4)
SPEEDS_KMH = (10, 15, 20, 25, 35, 50, 65, 85, 105, 120)
VEHICLES = ("emu8", "metro6", "freight4_empty", "freight4_loaded")
FLAT_WHEELS = ("1/left", "2/right", "3/right", "4/left")
COLUMNS = ["depth_mm", "speed_mps", "peak_ue", "amplitude_ue", "peak_force_kN", "static_kN",
           "seen_load_kN", "rounded", "impact_hz", "slope_hz", "sleeper_cosine", "to_sleeper_m", "to_grating_m",
           "revolution_spread", "vehicle", "tread_deg", "holdout"]
SLOPE_FLOOR, SLOPE_FLOOR_UE = 0.3, 3.0  # d ln d / d ln A* held >= 0.3 at A* = 3 ue (robust_fit)


def grid_jobs() -> list[tuple[str, float, str, float]]:
    """(vehicle, speed km/h, kind, depth mm) of the grid, 4 consecutive jobs of one vehicle and speed per run."""
    return [(c, v, k, d) for c in VEHICLES for v in SPEEDS_KMH for k in ("fresh", "rounded") for d in DEPTHS_MM]


def random_jobs(rng: np.random.Generator, runs: int) -> list[tuple[str, float, str, float]]:
    """``runs`` x 4 jobs: one random vehicle and speed per run, random kind and depth per flat."""
    jobs = []
    for _ in range(runs):
        consist, speed = str(rng.choice(VEHICLES)), round(float(rng.uniform(10, 120)), 1)
        jobs += [(consist, speed, str(rng.choice(["fresh", "rounded"])), round(float(rng.uniform(*RANDOM_DEPTH_MM)), 3))
                 for _ in FLAT_WHEELS]
    return jobs


def simulated_features(layout, params: FlatParams, jobs, rng: np.random.Generator, seed_base: int, holdout: bool
                       ) -> tuple[list[tuple], list[tuple[float, float]]]:
    """Per detected defect the ``COLUMNS``; and (sleeper offset m, ue/kN) per crossing."""
    foot = [s for s in layout.sensors if s.group == "foot"]
    foot_ids, foot_x = [s.id for s in foot], np.array([s.x_m for s in foot])
    features, loads = [], []
    for n, start in enumerate(range(0, len(jobs), len(FLAT_WHEELS))):
        batch = jobs[start:start + len(FLAT_WHEELS)]
        consist, speed = batch[0][:2]
        wheels = {key: {"flats": [{"depth_mm": d, "kind": k, "position_deg": float(rng.uniform(0, 360))}]}
                  for key, (c, v, k, d) in zip(FLAT_WHEELS, batch) if (c, v) == (consist, speed)}
        data = {"schema": "trackside.scenario/1", "seed": seed_base + n, "quiet_before_s": 1.0,
                "quiet_after_s": 1.0,
                "trains": [{"consist": consist, "vehicles": 1, "speed_kmh": speed,
                            "gap_before_s": 0.5, "wheels": wheels}]}
        passages, truths = simulate_and_segment(layout, data)
        if len(passages) != 1 or passages[0][0].axle_count != len(truths[0].axles):
            print(f"skipped run {seed_base + n}: segmentation gave axle counts "
                  f"{[p.axle_count for p, _ in passages]} for {len(truths[0].axles)}")
            continue
        (passage, windows), truth = passages[0], truths[0]
        results, _ = detect_flats(layout, passage, windows, params, None)
        prepared = {w.key: w for w in prepare_wheels(layout, windows, unusable_gratings(layout, passage.sensor_health),
                                                     params)}
        by_wheel = {(a.index, w.side): w for a in truth.axles for w in a.wheels}
        for key, result in results.items():
            true_wheel = by_wheel[key]
            if not holdout:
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
                amplitudes = [impact_amplitude_ue(hits[i]["peak_ue_by_grating"], foot_ids, foot_x, hits[i]["x_m"],
                                                  params) for i in group]
                x = strongest["x_m"]
                pulse_hz, slope_hz = hit_impact_frequencies_hz(prepared[key], strongest["t_s"],
                                                               strongest["peak_ue_by_grating"], params)
                features.append((flat.depth_mm, speed / 3.6, strongest["peak_ue"],
                                 impact_amplitude_ue(strongest["peak_ue_by_grating"], foot_ids, foot_x, x, params),
                                 truth_hit.peak_force_kN, true_wheel.static_load_kN,
                                 result.evidence["seen_load_kN"] or np.nan, flat.kind == "rounded",
                                 pulse_hz or np.nan, slope_hz or np.nan, sleeper_cosine_at(x, layout.sleepers_x_m),
                                 float(sleeper_offsets(np.array([x]), layout.sleepers_x_m)[0]),
                                 float(np.min(np.abs(foot_x - x))), max(amplitudes) / min(amplitudes),
                                 VEHICLES.index(consist), defect.tread_position_deg, holdout))
        print(f"run {seed_base + n}: {consist} {speed} km/h, {len(features)} defects so far", flush=True)
    return features, loads


def depth_design(f: dict[str, np.ndarray], params: FlatParams) -> np.ndarray:
    """Columns ``DEPTH_TERMS`` of the depth model, shape (n, 14), from the feature columns ``f``."""
    return depth_terms(**_logs(f, params), sleeper_cosine=f["sleeper_cosine"])


def kind_design(f: dict[str, np.ndarray], params: FlatParams) -> np.ndarray:
    """Columns ``KIND_TERMS`` of the kind model, shape (n, 14), from the feature columns ``f``."""
    return kind_terms(**_logs(f, params))


def _logs(f: dict[str, np.ndarray], params: FlatParams) -> dict[str, np.ndarray]:
    """The models' logs of the feature columns ``f``, exactly as the detector takes them."""
    return model_logs(f["amplitude_ue"], f["speed_mps"], f["seen_load_kN"], f["impact_hz"], f["slope_hz"], params)


def logistic_fit(design: np.ndarray, rounded: np.ndarray, ridge: float = 1e-3) -> np.ndarray:
    """Weights of P(rounded) = expit(design @ w) by maximum likelihood, a small ridge on all but the intercept
    (the classes separate almost perfectly at low speed, where the weights would otherwise grow without bound)."""
    penalty = np.full(design.shape[1], ridge)
    penalty[0] = 0.0

    def cost(w: np.ndarray) -> tuple[float, np.ndarray]:
        z = design @ w
        gradient = design.T @ (scipy.special.expit(z) - rounded) + 2 * penalty * w
        return float(np.sum(np.logaddexp(0.0, z) - rounded * z) + penalty @ w ** 2), gradient

    return scipy.optimize.minimize(cost, np.zeros(design.shape[1]), jac=True, method="L-BFGS-B").x


def robust_fit(design: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Coefficients of target ~ design, soft L1 at 0.1 (10 % in a log), the depth rising with A* at the weakest anomalies.

    Columns 1 and 2 of ``design`` are ln A* and (ln A*)^2.  A few hits whose peak is
    dominated by ringing or lost contact would otherwise drag the fit (hence soft L1); the
    curvature that the 10-180 ue anomalies call for would turn the relation over below
    ~12 ue (d ln d / d ln A* < 0), where a few noise-dominated small flats sit, so the slope
    at ``SLOPE_FLOOR_UE`` is held >= ``SLOPE_FLOOR`` (costs nothing within 30 %:
    bench run of 2026-12-13, 4-fold 91.6 % with the floor, 90.9 % without).
    """
    log_floor = np.log(SLOPE_FLOOR_UE)

    def coefficients(p: np.ndarray) -> np.ndarray:
        # p[1] is the slope at the floor anomaly: c1 = p1 - 2 q1 ln A_floor
        c = p.copy()
        c[1] = p[1] - 2.0 * p[2] * log_floor
        return c

    lower = np.full(design.shape[1], -np.inf)
    lower[1] = SLOPE_FLOOR
    start = np.zeros(design.shape[1])
    start[1] = SLOPE_FLOOR + 0.5
    p = scipy.optimize.least_squares(lambda p: design @ coefficients(p) - target, start, bounds=(lower, np.inf),
                                     loss="soft_l1", f_scale=0.1).x
    return coefficients(p)


def within(rel: np.ndarray) -> str:
    """Share of relative errors within 30 %, as text."""
    return f"{np.mean(np.abs(rel) <= 0.3):.0%}"


def residual_table(f: dict[str, np.ndarray], rel_by_model: dict[str, np.ndarray]) -> None:
    """Median signed depth error and share within 30 % per kind, against each candidate factor."""
    factors = {
        "speed km/h": (f["speed_mps"] * 3.6, (0, 20, 35, 50, 80, 100, 121)),
        "static load kN": (f["static_kN"], (0, 40, 80, 200)),
        "true depth mm": (f["depth_mm"], (0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.41)),
        "impact to nearest grating m": (f["to_grating_m"], (0, 0.025, 0.05, 0.08)),
        "impact to nearest sleeper m": (f["to_sleeper_m"], (0, 0.075, 0.15, 0.225, 0.31)),
        "revolution-to-revolution spread": (f["revolution_spread"], (1, 1.1, 1.3, 100)),
        "impact pulse RMS frequency Hz": (f["impact_hz"], (0, 300, 500, 700, 900, 2500)),
        "vehicle (0 emu8 1 metro6 2 empty 3 loaded)": (f["vehicle"], (0, 1, 2, 3, 4)),
        "tread position deg": (f["tread_deg"], (0, 90, 180, 270, 361)),
    }
    names = list(rel_by_model)
    print(f"{'factor':44s} {'range':>14s} {'kind':>8s} {'n':>4s}"
          + "".join(f" {n + ': median, w30':>24s}" for n in names))
    for factor, (values, edges) in factors.items():
        for lo, hi in zip(edges[:-1], edges[1:]):
            for kind, flag in (("fresh", 0), ("rounded", 1)):
                sel = (values >= lo) & (values < hi) & (f["rounded"] == flag)
                if sel.sum() < 3:
                    continue
                cells = "".join(f" {np.median(rel[sel]):+14.1%} {within(rel[sel]):>9s}"
                                for rel in rel_by_model.values())
                print(f"{factor:44s} {f'{lo:g}-{hi:g}':>14s} {kind:>8s} {sel.sum():4d}{cells}")


class DepthModels:
    """The pooled depth relation, and the kind model with one relation per kind, fitted on some rows."""

    def __init__(self, design: np.ndarray, kinds: np.ndarray, target: np.ndarray, rounded: np.ndarray,
                 measured: np.ndarray):
        self.pooled = robust_fit(design, target)
        self.fresh = robust_fit(design[~rounded], target[~rounded])
        self.rounded = robust_fit(design[rounded], target[rounded])
        self.kind_weights = logistic_fit(kinds[measured], rounded[measured].astype(float))

    def called_rounded(self, kinds: np.ndarray) -> np.ndarray:
        """Whether the kind model calls each row rounded (the detector's rule: probability >= 0.5)."""
        return scipy.special.expit(kinds @ self.kind_weights) >= 0.5

    def log_depth(self, name: str, design: np.ndarray, kinds: np.ndarray, measured: np.ndarray) -> np.ndarray:
        """ln d of each row by the pooled relation (``name`` "pooled") or as the detector takes it
        ("by kind": the called kind's relation where both frequencies were measured, else pooled)."""
        pooled = design @ self.pooled
        if name == "pooled":
            return pooled
        by_kind = np.where(self.called_rounded(kinds), design @ self.rounded, design @ self.fresh)
        return np.where(measured, by_kind, pooled)


def _coefficient_text(values: np.ndarray) -> str:
    return "(" + ", ".join(f"{v:.4f}" for v in values) + ")"


def report_depth(f: dict[str, np.ndarray], params: FlatParams) -> None:
    """Fit the pooled and the by-kind relations on the calibration rows; print the comparison and the values."""
    calibration, holdout = f["holdout"] == 0, f["holdout"] == 1
    design, kinds, target = depth_design(f, params), kind_design(f, params), np.log(f["depth_mm"])
    rounded = f["rounded"] == 1
    measured = np.isfinite(f["impact_hz"]) & np.isfinite(f["slope_hz"])

    def fitted(rows: np.ndarray) -> DepthModels:
        return DepthModels(design[rows], kinds[rows], target[rows], rounded[rows], measured[rows])

    def relative_error(models: DepthModels, name: str, rows: np.ndarray) -> np.ndarray:
        return np.exp(models.log_depth(name, design[rows], kinds[rows], measured[rows]) - target[rows]) - 1

    models = fitted(calibration)
    names = ("pooled", "by kind")
    rel_cal = {name: relative_error(models, name, calibration) for name in names}
    rel_hold = {name: relative_error(models, name, holdout) for name in names}
    rows = np.flatnonzero(calibration)
    folds = np.arange(rows.size) % 4
    cross = {name: np.empty(rows.size) for name in names}
    for k in range(4):
        train, test = np.zeros_like(calibration), np.zeros_like(calibration)
        train[rows[folds != k]], test[rows[folds == k]] = True, True
        fold_models = fitted(train)
        for name in names:
            cross[name][folds == k] = relative_error(fold_models, name, test)
    print(f"\nresidual of the depth estimate against candidate factors, calibration set ({calibration.sum()} defects)")
    residual_table({k: v[calibration] for k, v in f.items()}, rel_cal)
    coef = models.pooled
    print("\ndepth_coefficients =", tuple(round(float(c), 4) for c in coef[[0, 1, 3]]))
    print("depth_quadratic_coefficients =", tuple(round(float(c), 4) for c in coef[[2, 4]]))
    print("depth_speed_cubic_coefficient =", round(float(coef[5]), 4))
    print("depth_load_exponent =", round(float(coef[6]), 4))
    print("depth_load_speed_coefficient =", round(float(coef[7]), 4))
    print("depth_frequency_coefficients =", tuple(round(float(c), 4) for c in coef[8:11]))
    print("depth_slope_frequency_coefficients =", tuple(round(float(c), 4) for c in coef[11:13]))
    print("depth_sleeper_coefficient =", round(float(coef[13]), 4))
    print("depth_kind_weights =", _coefficient_text(models.kind_weights))
    print("depth_fresh_coefficients =", _coefficient_text(models.fresh))
    print("depth_rounded_coefficients =", _coefficient_text(models.rounded))
    log_a = np.log(np.geomspace(3.0, 300.0, 50))
    for name, c in (("pooled", models.pooled), ("fresh", models.fresh), ("rounded", models.rounded)):
        slope = c[1] + 2 * c[2] * log_a
        print(f"  {name}: d ln d / d ln A* over 3-300 ue: {slope.min():.3f}..{slope.max():.3f}"
              + ("" if slope.min() > 0 else "  NOT MONOTONIC: do not use"))
    called = models.called_rounded(kinds[holdout & measured])
    truth = rounded[holdout & measured]
    print(f"  kind model on the hold-out: fresh called fresh {np.mean(~called[~truth]):.1%}, rounded called "
          f"rounded {np.mean(called[truth]):.1%} ({(~measured[holdout]).sum()} hits without both frequencies: pooled)")
    vehicles = f["vehicle"][holdout]
    for name in names:
        line = f"  {name}: calibration within 30 % {within(rel_cal[name])}, 4-fold cross-validated " \
               f"{within(cross[name])}; hold-out ({holdout.sum()})"
        for kind, flag in (("fresh", False), ("rounded", True)):
            sel = rounded[holdout] == flag
            line += f" {kind} {within(rel_hold[name][sel])} (median {np.median(rel_hold[name][sel]):+.1%})"
        line += ", by vehicle " + " ".join(f"{v} {within(rel_hold[name][vehicles == i])}"
                                           for i, v in enumerate(VEHICLES))
        print(line)
    # Without the layout's sleepers the support term is 0 (its mean over a bay): the same coefficients.
    no_sleepers = design[holdout].copy()
    no_sleepers[:, -1] = 0.0
    rel_no_sleepers = np.exp(models.log_depth("by kind", no_sleepers, kinds[holdout], measured[holdout])
                             - target[holdout]) - 1
    print("  by kind, sleepers unknown: hold-out" + "".join(
        f" {kind} {within(rel_no_sleepers[rounded[holdout] == flag])}"
        for kind, flag in (("fresh", False), ("rounded", True))))


def report_impact(f: dict[str, np.ndarray]) -> None:
    """Fit and print the impact-force model on its documented basis: fresh flats at the blind test's speeds."""
    basis = (f["rounded"] == 0) & (f["speed_mps"] * 3.6 <= 50) & (f["holdout"] == 0)
    impact_design = np.column_stack([np.ones(basis.sum()), f["peak_ue"][basis]])
    increment = (f["peak_force_kN"] - f["static_kN"])[basis]
    k, *_ = np.linalg.lstsq(impact_design, increment, rcond=None)
    impact_err = impact_design @ k - increment
    print("impact_coefficients (fresh flats <= 50 km/h) =", tuple(round(float(c), 3) for c in k))
    print(f"  impact error: RMS {np.sqrt(np.mean(impact_err ** 2)):.1f} kN "
          f"(true increments {np.min(increment):.0f}..{np.max(increment):.0f} kN)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--random-runs", type=int, default=400, help="random vehicles in the calibration set")
    parser.add_argument("--holdout-runs", type=int, default=300, help="random vehicles in the hold-out set")
    parser.add_argument("--save", type=Path, help="also write the fitted features to this .npz file")
    parser.add_argument("--load", type=Path, help="fit features saved by --save instead of simulating")
    args = parser.parse_args()
    warnings.simplefilter("ignore", UserWarning)
    params = FlatParams()
    if args.load:
        rows = np.load(args.load)["features"]
    else:
        layout = default_layout()
        grid, grid_loads = simulated_features(layout, params, grid_jobs(),
                                              np.random.default_rng(11), 900, holdout=False)
        rng = np.random.default_rng(21)
        extra, extra_loads = simulated_features(layout, params, random_jobs(rng, args.random_runs), rng, 5000,
                                                holdout=False)
        rng = np.random.default_rng(22)
        held, _ = simulated_features(layout, params, random_jobs(rng, args.holdout_runs), rng, 7000, holdout=True)
        rows = np.array(grid + extra + held, dtype=float)
        loads = grid_loads + extra_loads
        offsets = sorted({o for o, _ in loads})
        table = [(o, round(float(np.median([g for oo, g in loads if oo == o])), 3)) for o in offsets]
        print("influence_peak_ue_per_kN =", table)
    if args.save:
        np.savez(args.save, features=rows, columns=COLUMNS)
    features = dict(zip(COLUMNS, rows.T))
    report_depth(features, params)
    report_impact(features)


if __name__ == "__main__":
    main()
