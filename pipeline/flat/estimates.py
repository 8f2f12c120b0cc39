"""Flat size and impact force from a confirmed hit's anomaly.

The calibration is empirical, fitted by ``bench/flat_calibrate.py`` to simulated flats of
known depth at known speed (the simulator's Hertz-contact wheel on the discrete-support
rail), in the two-step spirit of seed 001 (flat size <-> impact force per speed):

    ln d = c0 + c1 ln A* + q1 (ln A*)^2 + c2 ln v + q2 (ln v)^2 + q3 (ln v)^3
           + (c3 + c4 ln v) ln(P / P_ref)
                        (d in mm, A* in microstrain, v in m/s, P static wheel load)
    P_max - P_static = k0 + k1 A         (kN)

What each term assumes:

* A* is the anomaly at the impact point (:func:`impact_amplitude_ue`), not at the
  nearest grating, which can be half the 0.15 m pitch away.  The foot strain of a load at
  distance r follows the bending moment of a beam on an elastic foundation,
  mu(beta r) = exp(-beta r)(cos beta r - sin beta r); beta = 1.33 1/m gives the 0.64 the
  gratings either side of an impact see 0.15 m away (tests/sim/test_physics.py: 0.55-0.75).
  A* is the least-squares amplitude of that shape over the hit's gratings within one pitch,
  so both gratings bracketing the impact count.  The revolution with the strongest anomaly
  is used (the geometric mean over the revolutions seen did no better on the calibration set).
* c1 and q1: the anomaly grows more slowly than the depth once the wheel loses contact
  over a deep flat (seed 001's Hertz impact: the force saturates), so ln d is convex in
  ln A* rather than a power law (q1 > 0 on the calibration set).
* c2, q2, q3: at a given depth the impact first strengthens with speed, then the wheel
  loses contact and it weakens, then it rises again towards the P2 resonance (the
  rise-fall-rise of seed-papers.md section C), not a power law; a cubic in ln v is the
  lowest polynomial of that shape.  It holds over the calibrated 10-120 km/h only:
  slower or faster wheels are estimated with the relation at the nearer end.
* c3 and c4: a lighter wheel (empty wagon) strikes a flat of the same depth more weakly,
  and it loses contact at a lower speed (the wheel follows the flat while the drop's
  acceleration, ~v^2/R, is below the load's over the unsprung mass), so the speed
  dependence changes with the load; P is the wheel's estimated static load, P_ref 70 kN.
* The fit pools fresh and rounded flats, so the depth is their compromise
  (bench/flat_calibrate.py prints the error per kind).  The hit's spread along the rail
  (mean anomaly 0.22-0.53 m away over A*) does tell them apart below 50 km/h (median 0.5
  fresh, 0.3 rounded; the sharp impact rings along the rail), but it overlaps above, and as
  a further term it gained under one point within 30 %: not used.  The sleeper position
  under the impact matters too (~3 points within 30 % on the calibration set) but is not
  known where the estimate is made.
* The quadratic in ln A* holds only over the calibrated range (A* 3-300 ue):
  ``bench/flat_calibrate.py`` checks that d still rises with A* there.

On the calibration set (363 defects) 88 % of depths are within 30 %, also 4-fold
cross-validated (fresh 93 %, rounded 82 %; the previous relation, on the largest anomaly
with ln A, ln v, ln P alone: 80 %); on 643 other single-vehicle defects (other seeds and
tread positions) fresh 89 % and rounded 78 % (previous 80 % and 78 %).  Flats of 0.1 mm come out
~15-25 % deep and 0.35 mm ones ~10 % shallow: the pooled scatter of A* shrinks the fit.

Length assumes the fresh (chord) relation d = R - sqrt(R^2 - L^2/4) ~ L^2/(8R); a rounded
flat of the same depth is sqrt(2) longer (d = L^2 / (16 R)).  The impact-force model (on the
hit's largest anomaly A on any grating) was fitted on fresh flats on EMU cars at
10-50 km/h (RMS 13 kN there).
"""

from __future__ import annotations

import numpy as np

from pipeline.flat.params import FlatParams


def bending_decay(distance_m: np.ndarray, decay_per_m: float) -> np.ndarray:
    """Foot strain at ``distance_m`` from a point load relative to the strain under it.

    mu(u) = exp(-u) (cos u - sin u), u = beta |x| (beam on an elastic foundation), shape of
    ``distance_m``.
    """
    u = decay_per_m * np.abs(np.asarray(distance_m, dtype=float))
    return np.exp(-u) * (np.cos(u) - np.sin(u))


def impact_amplitude_ue(peaks_ue: dict[str, float], grating_ids: tuple[str, ...] | list[str],
                        grating_x_m: np.ndarray, impact_x_m: float, params: FlatParams) -> float:
    """Anomaly (microstrain) at the impact point, fitted across the hit's gratings.

    Least squares of A* mu(beta r_g) = A_g over the hit's gratings within
    ``params.depth_fit_reach_m`` of the impact: A* = sum mu_g A_g / sum mu_g^2.  When
    none is that near (a dead grating under the impact), the nearest one alone is used.

    Parameters
    ----------
    peaks_ue : dict of str to float
        The hit's largest anomaly per grating id, microstrain.
    grating_ids : sequence of str
        Ids of the wheel's gratings, shape (n_g,); must hold every key of ``peaks_ue``.
    grating_x_m : ndarray, shape (n_g,)
        Their positions on the layout axis, m.
    impact_x_m : float
        Wheel position at the hit, m.
    params : FlatParams
    """
    if not peaks_ue:
        raise ValueError("impact_amplitude_ue: the hit has no grating peaks")
    x_of = dict(zip(grating_ids, np.asarray(grating_x_m, dtype=float).tolist()))
    missing = sorted(set(peaks_ue) - set(x_of))
    if missing:
        raise ValueError(f"impact_amplitude_ue: gratings {missing} are not among the wheel's gratings")
    peaks = np.array(list(peaks_ue.values()), dtype=float)
    distance = np.abs(np.array([x_of[g] for g in peaks_ue]) - impact_x_m)
    near = distance <= max(params.depth_fit_reach_m, float(distance.min()))
    decay = bending_decay(distance[near], params.depth_decay_per_m)
    return float(decay @ peaks[near] / (decay @ decay))


def depth_mm(peak_ue: float, speed_mps: float, static_load_kN: float | None, params: FlatParams) -> float:
    """Flat depth (mm) from the hit's anomaly at the impact point, the wheel speed and its static load.

    Parameters
    ----------
    peak_ue : float
        Anomaly at the impact point A* (:func:`impact_amplitude_ue`), microstrain.
    speed_mps : float
        Wheel speed, m/s; held to ``params.depth_speed_range_kmh``.
    static_load_kN : float or None
        Quasi-static wheel load, kN; None takes the reference load (no load correction).
    params : FlatParams
    """
    if not (peak_ue > 0 and speed_mps > 0):
        raise ValueError(f"depth_mm: need a positive anomaly and speed, got {peak_ue} ue, {speed_mps} m/s")
    c0, c1, c2 = params.depth_coefficients
    q1, q2 = params.depth_quadratic_coefficients
    q3 = params.depth_speed_cubic_coefficient
    slowest, fastest = params.depth_speed_range_kmh
    log_a, log_v = np.log(peak_ue), np.log(np.clip(speed_mps, slowest / 3.6, fastest / 3.6))
    load = static_load_kN if static_load_kN else params.depth_reference_load_kN
    log_load = np.log(load / params.depth_reference_load_kN)
    return float(np.exp(c0 + c1 * log_a + q1 * log_a ** 2 + c2 * log_v + q2 * log_v ** 2 + q3 * log_v ** 3
                        + (params.depth_load_exponent + params.depth_load_speed_coefficient * log_v) * log_load))


def chord_length_mm(depth: float, diameter_m: float) -> float:
    """Length (mm) of a fresh flat (chord) of ``depth`` mm on a wheel of ``diameter_m``.

    L = 2 sqrt(2 R d - d^2), the exact chord of a circle of radius R at depth d.
    """
    radius_mm = diameter_m * 500.0
    return float(2.0 * np.sqrt(max(2.0 * radius_mm * depth - depth * depth, 0.0)))


def impact_kN(static_load_kN: float, peak_ue: float, params: FlatParams) -> float:
    """Peak wheel-rail force (kN) of the hit from its largest anomaly on any grating (microstrain)."""
    k0, k1 = params.impact_coefficients
    return float(static_load_kN + k0 + k1 * peak_ue)
