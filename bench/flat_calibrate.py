"""Fit the flat detector's calibration to simulated flats of known size.

Simulates single vehicles (an EMU car, an empty and a loaded freight wagon: static wheel
loads 25-120 kN) with fresh and rounded flats of known depth at 15-110 km/h, runs them
through the simulator, the segmentation and ``detect_flats`` with the current parameters,
and fits

* ``influence_peak_ue_per_kN``: crossing strain / true static wheel load per grating
  distance from the nearest sleeper;
* ``depth_coefficients``, ``depth_load_exponent``: ln d = c0 + c1 ln A + c2 ln v
  + c3 ln(P / P_ref) (A = peak anomaly in microstrain, v in m/s, P the estimated static
  wheel load) by robust least squares on the detected defects of both kinds together: the anomaly
  does not tell a rounded flat from a fresh one of the same depth, so the fit is their
  compromise (the error per kind is printed);
* ``impact_coefficients``: P_max - P_static = k0 + k1 A (kN) against the simulator's
  peak hit force.

It prints the values to paste into ``pipeline/flat/params.py`` and the fit errors.

    .venv/bin/python bench/flat_calibrate.py            # ~4 min on one core
    .venv/bin/python bench/flat_calibrate.py --kinds fresh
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
from pipeline.flat.wheel import influence_peak, sleeper_offsets  # noqa: E402
from schemas.layout import default_layout  # noqa: E402

DEPTHS_MM = (0.1, 0.2, 0.35)
SPEEDS_KMH = (15, 30, 60, 110)
VEHICLES = ("emu8", "freight4_empty", "freight4_loaded")
FLAT_WHEELS = ("1/left", "3/right")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--save", type=Path, help="also write the fitted features to this .npz file")
    parser.add_argument("--kinds", nargs="+", choices=["fresh", "rounded"], default=["fresh", "rounded"])
    args = parser.parse_args()
    warnings.simplefilter("ignore", UserWarning)
    layout = default_layout()
    params = FlatParams()
    rng = np.random.default_rng(7)
    jobs = [(c, v, k, d) for c in VEHICLES for v in SPEEDS_KMH for k in args.kinds for d in DEPTHS_MM]
    features, loads = [], []
    for n, start in enumerate(range(0, len(jobs), len(FLAT_WHEELS))):
        batch = jobs[start:start + len(FLAT_WHEELS)]
        consist, speed = batch[0][:2]
        wheels = {key: {"flats": [{"depth_mm": d, "kind": k,
                                   "position_deg": float(rng.uniform(-25, 25) % 360)}]}
                  for key, (c, v, k, d) in zip(FLAT_WHEELS, batch) if (c, v) == (consist, speed)}
        data = {"schema": "trackside.scenario/1", "seed": 500 + n, "quiet_before_s": 1.0,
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
        sensors = {s.id: s for s in layout.sensors}
        for key, result in results.items():
            true_wheel = by_wheel[key]
            for gid, load in result.evidence["crossing_loads_kN"].items():
                offset = float(sleeper_offsets(np.array([sensors[gid].x_m]), layout.sleepers_x_m)[0])
                strain = load * float(influence_peak(np.array([offset]), params)[0])
                loads.append((round(offset, 3), strain / true_wheel.static_load_kN))
            if not true_wheel.flats:
                continue
            flat = true_wheel.flats[0]
            for defect in result.flat.defects:
                hit = min(flat.hits, key=lambda h: abs(h.t_s - defect.t_hit_s))
                if abs(hit.t_s - defect.t_hit_s) > 0.05:
                    continue
                peak = max(h["peak_ue"] for h in result.evidence["hits"] if abs(h["t_s"] - defect.t_hit_s) < 1e-9)
                features.append((flat.depth_mm, speed / 3.6, peak, hit.peak_force_kN,
                                 true_wheel.static_load_kN, result.static_load_kN or np.nan,
                                 flat.kind == "rounded"))
        print(f"run {n}: {consist} {speed} km/h, {len(features)} defects so far", flush=True)

    offsets = sorted({o for o, _ in loads})
    table = [(o, round(float(np.median([g for oo, g in loads if oo == o])), 3)) for o in offsets]
    print("influence_peak_ue_per_kN =", table)

    f = np.array(features, dtype=float)
    if args.save:
        np.savez(args.save, features=f,
                 columns=["depth_mm", "speed_mps", "peak_ue", "peak_force_kN", "static_kN",
                          "estimated_static_kN", "rounded"])
    depth, speed, peak, force, static, estimated_static, rounded = f.T
    load = np.where(np.isfinite(estimated_static), estimated_static, params.depth_reference_load_kN)
    design = np.column_stack([np.ones_like(peak), np.log(peak), np.log(speed),
                              np.log(load / params.depth_reference_load_kN)])
    # Robust (soft L1 at 10 % in ln d): a few hits whose peak is dominated by ringing or lost
    # contact would otherwise drag the fit.
    coef = scipy.optimize.least_squares(lambda c: design @ c - np.log(depth), np.zeros(design.shape[1]),
                                        loss="soft_l1", f_scale=0.1).x
    fitted = np.exp(design @ coef)
    rel = fitted / depth - 1
    print("depth_coefficients =", tuple(round(float(c), 4) for c in coef[:3]))
    print("depth_load_exponent =", round(float(coef[3]), 4))
    print(f"  depth error: median |rel| {np.median(np.abs(rel)):.1%}, max {np.max(np.abs(rel)):.1%} "
          f"over {len(depth)} defects")
    for name, sel in (("fresh", rounded == 0), ("rounded", rounded == 1)):
        if sel.any():
            print(f"  {name}: median signed error {np.median(rel[sel]):+.1%}, within 30 % "
                  f"{np.mean(np.abs(rel[sel]) <= 0.3):.0%} ({sel.sum()})")
    for d in DEPTHS_MM:
        sel = np.isclose(depth, d)
        if sel.any():
            print(f"  {d:.2f} mm: estimated {np.round(fitted[sel], 3).tolist()}")
    impact_design = np.column_stack([np.ones_like(peak), peak])
    k, *_ = np.linalg.lstsq(impact_design, force - static, rcond=None)
    impact_err = impact_design @ k - (force - static)
    print("impact_coefficients =", tuple(round(float(c), 3) for c in k))
    print(f"  impact error: RMS {np.sqrt(np.mean(impact_err ** 2)):.1f} kN "
          f"(true increments {np.min(force - static):.0f}..{np.max(force - static):.0f} kN)")


if __name__ == "__main__":
    main()
