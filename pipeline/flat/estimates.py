"""Flat size and impact force from a confirmed hit's anomaly.

The calibration is empirical, fitted by ``bench/flat_calibrate.py`` to simulated flats of
known depth at known speed (the simulator's Hertz-contact wheel on the discrete-support
rail), in the two-step spirit of seed 001 (flat size <-> impact force per speed):

    ln d = c0 + c1 ln A* + q1 (ln A*)^2 + c2 ln v + q2 (ln v)^2 + q3 (ln v)^3
           + (c3 + c4 ln v) ln(P / P_ref)
           + (f0 + f1 ln v + f2 (ln v)^2) ln(f / f_ref) + (g0 + g1 ln v) ln(g / f_ref)
           + s cos(2 pi x_s / p)
                        (d in mm, A* in microstrain, v in m/s, P static wheel load,
                         f, g RMS frequencies of the impact pulse and of its slope,
                         x_s impact to nearest sleeper, p sleeper pitch)
    P_max - P_static = k0 + k1 A         (kN)

The relation is fitted three times: on both kinds of flat together (the pooled relation, the
named ``depth_*`` parameters) and on fresh and on rounded flats alone
(``depth_fresh_coefficients``, ``depth_rounded_coefficients``, one coefficient per term in the
order above).  A logistic model of the kind, P(rounded) = 1 / (1 + exp(-w . t)) with t the
``KIND_TERMS`` of :mod:`pipeline.flat.params` (1, ln f, ln g, ln v, ln P, ln A*, their
products with ln v and ln P, (ln v)^2 and the frequencies with it), calls each hit fresh or
rounded and its kind's relation gives the depth (:func:`flat_size`); a hit without both
frequencies measured keeps the pooled relation and no kind.  Why: the pooled relation must
average the kinds where the sharpness terms cannot separate them, so it reads an empty
wagon's fresh flats ~-20 % and its rounded ones ~+15 % (median), and the kinds differ in
length by sqrt(2) at the same depth; the kind model's products let the frequencies' meaning
change with speed and load, which the pooled relation's additive terms cannot.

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
  ln A* rather than a power law (q1 > 0).  The fit holds d ln d / d ln A* >= 0.3 at 3 ue:
  free, the curvature the 10-180 ue anomalies call for turns the relation over below ~12 ue.
* c2, q2, q3: at a given depth the impact first strengthens with speed, then the wheel
  loses contact and it weakens, then it rises again towards the P2 resonance (the
  rise-fall-rise of seed-papers.md section C), not a power law; a cubic in ln v is the
  lowest polynomial of that shape.  It holds over the calibrated 10-120 km/h only:
  slower or faster wheels are estimated with the relation at the nearer end.
* c3 and c4: a lighter wheel (empty wagon) strikes a flat of the same depth more weakly,
  and it loses contact at a lower speed (the wheel follows the flat while the drop's
  acceleration, ~v^2/R, is below the load's over the unsprung mass), so the speed
  dependence changes with the load; P is the wheel's estimated static load, P_ref 70 kN.
* f0, f1, f2 (sharpness): a fresh flat's chord ends in an edge the wheel drops off, a
  rounded flat of the same depth is a smooth dip sqrt(2) longer, so the rounded one loads
  the rail in a longer, smoother pulse and, at the same depth, leaves a different anomaly
  (the previous relation, pooling both kinds, read rounded flats +13 % below 20 km/h,
  -15 % at 35-50 km/h and +16 % above 100 km/h, fresh ones the other way round).  f is the
  RMS frequency of the high-passed strain on the hit's strongest grating over +-0.15 m of
  rolling (:func:`hit_impact_frequencies_hz`); it tells the kinds apart at every speed (area
  under the ROC curve 0.92-0.96 per speed band on the calibration grid; the hit's spread
  along the rail, tried before, overlaps above 50 km/h), and as a continuous term it carries the
  kind's effect without a decision.  Its weight depends on speed (the pulse's length in
  time is ~ L / v) as a quadratic in ln v; f_ref = 1 kHz.
* g0, g1 (edge): g, the RMS frequency of the pulse's first difference, equals f for a pure
  tone and exceeds it the more of the energy sits above f: the fresh flat's edge on top of
  the dip.  With f it tells the kinds apart better on light wheels that leave the rail over
  the flat (empty wagons, area under the ROC curve by speed band: f 0.85-0.92, g 0.77-0.99).
* s (sleeper bay): the same flat reads weaker within 0.15 m of a sleeper, where the rail is
  held down, and stronger in the middle of the bay (the previous relation: -9 % fresh, -3 %
  rounded near a sleeper, +5 % and +10 % mid-span, median); cos(2 pi x_s / p) is +1
  over a sleeper, -1 mid-span, and 0 (its mean over a bay) when the sleepers are not
  known, so the relation stays unbiased without them.
* Factors that showed no structure in the residual (within +-4 % per bin and kind): the
  impact's distance to the nearest grating, the revolution-to-revolution spread of A*, the
  tread position, the vehicle beyond its load.
* The quadratic in ln A* holds only over the calibrated range (A* 3-300 ue):
  ``bench/flat_calibrate.py`` checks that d still rises with A* there.

Calibration set 2060 defects (a grid of 4 vehicles x 10 speeds 10-120 km/h x 2 kinds x 6
depths 0.1-0.35 mm, and 400 random vehicles, kinds, speeds and depths 0.1-0.4 mm; the load
as the gratings see it, evidence "seen_load_kN"), hold-out 1210 more (other seeds).  Pooled
relation: 4-fold cross-validated within 30 % 92 %; hold-out fresh 95 %, rounded 90 % (median
-6.7 %, +3.0 %), empty wagons 85 %.  By kind: 4-fold 95 %; hold-out fresh 96 %, rounded 92 %
(median -0.1 %, -0.4 %), empty wagons 90 % (without the sleepers 95 %, 92 %); the kind model
calls 96.6 % of the hold-out's fresh flats fresh and 95.3 % of its rounded ones rounded.  With
the true kind the relations would reach 99 % / 96 %: what is left is mostly the kind called
wrong above 100 km/h and on empty wagons (the impact pulse is ~1 ms, five samples at 5 kHz),
and flats of 0.1-0.15 mm, whose anomaly is near the noise.

Length: the chord d = R - sqrt(R^2 - L^2/4) ~ L^2/(8R) for a fresh flat or one of unknown
kind; a rounded flat of the same depth is sqrt(2) longer (d = L^2 / (16 R)).  The impact-force model (on the
hit's largest anomaly A on any grating) was fitted on fresh flats on EMU cars at
10-50 km/h (RMS 13 kN there).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Literal, NamedTuple

import numpy as np
import scipy.special

from pipeline.flat.params import FlatParams
from pipeline.flat.wheel import PreparedWheel, sleeper_offsets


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


def pulse_frequency_hz(strain_ue: np.ndarray, rate_hz: float) -> float | None:
    """RMS frequency (Hz) of a strain pulse from its differences: how sharp the impact is.

    f = (rate / pi) arcsin(sqrt(mean(diff(x)^2) / mean(x^2)) / 2): a sampled sinusoid of
    frequency f has mean(diff^2) / mean(x^2) = 4 sin^2(pi f / rate) (over whole periods), so
    a pulse gets the frequency its energy sits at on average.  NaN samples are left out of
    both means.

    Parameters
    ----------
    strain_ue : ndarray, shape (n,)
        The pulse (high-passed strain, microstrain), NaN where lost.
    rate_hz : float
        Sample rate, Hz.

    Returns
    -------
    float or None
        None when the pulse has fewer than 3 finite samples or no energy.
    """
    x = np.asarray(strain_ue, dtype=float)
    if np.isfinite(x).sum() < 3:
        return None
    energy = _nan_mean(x * x)
    differences = np.diff(x)
    if not (energy > 0 and np.isfinite(differences).any()):
        return None
    ratio = _nan_mean(differences * differences) / energy
    return float(rate_hz / np.pi * np.arcsin(min(np.sqrt(ratio) / 2.0, 1.0)))


def _nan_mean(values: np.ndarray) -> np.float64:
    """``np.nanmean`` of a 1-D array with at least one non-NaN value, the same sum, without its ~20 us of overhead."""
    kept = ~np.isnan(values)
    return np.where(kept, values, 0.0).sum() / kept.sum()


def hit_impact_frequencies_hz(wheel: PreparedWheel, t_s: float, peaks_ue: dict[str, float],
                              params: FlatParams) -> tuple[float | None, float | None]:
    """RMS frequencies (Hz) of a hit's pulse and of its slope, on its strongest grating.

    The pulse is the high-passed strain (``wheel.residual_ue``) of the grating with the
    largest of ``peaks_ue`` (the hit's largest anomaly per grating id, microstrain) over
    +-``params.impact_frequency_reach_m`` of rolling around the excitation time ``t_s`` (s);
    its slope is its first difference.  Both are :func:`pulse_frequency_hz`: for a pure tone
    they are equal, and the slope's is the higher the more of the pulse's energy sits above
    its mean frequency (a sharp edge in a smooth pulse).
    """
    column = wheel.grating_ids.index(max(peaks_ue, key=peaks_ue.get))
    at = int(round((t_s - wheel.t0_s) * wheel.rate_hz)) - int(wheel.segment_start[column])
    half = max(int(round(params.impact_frequency_reach_m / wheel.speed_mps * wheel.rate_hz)), 2)
    pulse = wheel.residual_ue[max(at - half, 0):max(at + half + 1, 0), column]
    return pulse_frequency_hz(pulse, wheel.rate_hz), pulse_frequency_hz(np.diff(pulse), wheel.rate_hz)


def sleeper_cosine_at(x_m: float, sleepers_x_m: Sequence[float]) -> float:
    """cos(2 pi s / p) of a rail position: +1 over a sleeper, -1 mid-span.

    s is the distance (m) to the nearest sleeper, p the sleepers' median spacing (m).
    """
    sleepers = tuple(sleepers_x_m)
    offset = float(sleeper_offsets(np.array([x_m]), sleepers)[0])
    return float(np.cos(2.0 * np.pi * offset / _sleeper_pitch_m(sleepers)))


@functools.lru_cache(maxsize=8)
def _sleeper_pitch_m(sleepers_x_m: tuple[float, ...]) -> float:
    """Median spacing (m) of a layout's sleepers; a site has one layout, so this is computed once."""
    return float(np.median(np.diff(np.asarray(sleepers_x_m, dtype=float))))


class FlatSize(NamedTuple):
    """A flat's estimated depth (mm) and kind ("fresh", "rounded", or None where not told) and
    the kind model's probability that it is rounded (None where not told)."""

    depth_mm: float
    kind: Literal["fresh", "rounded"] | None
    rounded_probability: float | None


def depth_terms(log_a, log_v, log_load, log_f, log_g, sleeper_cosine) -> np.ndarray:
    """The log depth model's terms (``DEPTH_TERMS`` of :mod:`pipeline.flat.params`), shape (..., 14),
    from the logs of the anomaly, speed, load and frequencies (arrays of one shape, or scalars)."""
    log_a, log_v, log_load, log_f, log_g, sleeper_cosine = np.broadcast_arrays(
        *(np.asarray(x, dtype=float) for x in (log_a, log_v, log_load, log_f, log_g, sleeper_cosine)))
    return np.stack([np.ones_like(log_a), log_a, log_a ** 2, log_v, log_v ** 2, log_v ** 3, log_load,
                     log_load * log_v, log_f, log_f * log_v, log_f * log_v ** 2, log_g, log_g * log_v,
                     sleeper_cosine], axis=-1)


def kind_terms(log_a, log_v, log_load, log_f, log_g) -> np.ndarray:
    """The kind model's terms (``KIND_TERMS`` of :mod:`pipeline.flat.params`), shape (..., 14)."""
    log_a, log_v, log_load, log_f, log_g = np.broadcast_arrays(
        *(np.asarray(x, dtype=float) for x in (log_a, log_v, log_load, log_f, log_g)))
    return np.stack([np.ones_like(log_a), log_f, log_g, log_v, log_load, log_a, log_f * log_v, log_g * log_v,
                     log_f * log_load, log_g * log_load, log_a * log_v, log_v ** 2, log_f * log_v ** 2,
                     log_g * log_v ** 2], axis=-1)


def flat_size(peak_ue: float, speed_mps: float, static_load_kN: float | None, params: FlatParams, *,
              impact_hz: float | None = None, slope_hz: float | None = None,
              sleeper_cosine: float | None = None) -> FlatSize:
    """Flat depth (mm) and kind from the hit's anomaly at the impact point, the wheel speed and its load.

    With a kind model (``params.depth_kind_weights``) and both frequencies measured, the hit
    is called rounded when the model's probability is >= 0.5, fresh otherwise, and the
    relation fitted on that kind gives the depth; else the pooled relation, kind None.

    Parameters
    ----------
    peak_ue : float
        Anomaly at the impact point A* (:func:`impact_amplitude_ue`), microstrain.
    speed_mps : float
        Wheel speed, m/s; held to ``params.depth_speed_range_kmh``.
    static_load_kN : float or None
        Wheel load as the gratings see it, kN; None takes the reference load (no load correction).
    params : FlatParams
    impact_hz, slope_hz : float or None
        RMS frequencies of the impact pulse and of its slope (:func:`hit_impact_frequencies_hz`),
        Hz; None takes ``params.depth_reference_impact_hz`` (no sharpness correction, kind not told).
    sleeper_cosine : float or None
        cos(2 pi s / p) of the impact point (:func:`sleeper_cosine_at`), in [-1, 1]; None
        (sleepers unknown) takes 0, the mean over a sleeper bay.
    """
    if not (peak_ue > 0 and speed_mps > 0):
        raise ValueError(f"flat_size: need a positive anomaly and speed, got {peak_ue} ue, {speed_mps} m/s")
    for name, value in (("impact_hz", impact_hz), ("slope_hz", slope_hz)):
        if value is not None and not value > 0:
            raise ValueError(f"flat_size: {name} must be positive, got {value}")
    if sleeper_cosine is not None and not -1.0 <= sleeper_cosine <= 1.0:
        raise ValueError(f"flat_size: sleeper_cosine must be in [-1, 1], got {sleeper_cosine}")
    logs = model_logs(peak_ue, speed_mps, static_load_kN or np.nan, np.nan if impact_hz is None else impact_hz,
                      np.nan if slope_hz is None else slope_hz, params)
    terms = depth_terms(**logs, sleeper_cosine=sleeper_cosine or 0.0)
    if not (params.depth_kind_weights and impact_hz is not None and slope_hz is not None):
        return FlatSize(float(np.exp(terms @ np.array(params.depth_pooled_coefficients))), None, None)
    probability = float(scipy.special.expit(kind_terms(**logs) @ np.array(params.depth_kind_weights)))
    kind = "rounded" if probability >= 0.5 else "fresh"
    coefficients = params.depth_rounded_coefficients if kind == "rounded" else params.depth_fresh_coefficients
    return FlatSize(float(np.exp(terms @ np.array(coefficients))), kind, probability)


def model_logs(peak_ue, speed_mps, load_kN, impact_hz, slope_hz, params: FlatParams) -> dict[str, np.ndarray]:
    """The depth and kind models' logs ``log_a, log_v, log_load, log_f, log_g`` (arrays of one
    shape, or scalars), as :func:`flat_size` takes them and ``bench/flat_calibrate.py`` fits
    them: the speed (m/s) held to ``params.depth_speed_range_kmh``; a load (kN) or frequency
    (Hz) that is NaN (not known) at its reference, so its terms vanish."""
    def known_or(values, reference: float) -> np.ndarray:
        values = np.asarray(values, dtype=float)
        return np.where(np.isfinite(values), values, reference)

    slowest, fastest = params.depth_speed_range_kmh
    load_ref, hz_ref = params.depth_reference_load_kN, params.depth_reference_impact_hz
    return {"log_a": np.log(peak_ue), "log_v": np.log(np.clip(speed_mps, slowest / 3.6, fastest / 3.6)),
            "log_load": np.log(known_or(load_kN, load_ref) / load_ref),
            "log_f": np.log(known_or(impact_hz, hz_ref) / hz_ref), "log_g": np.log(known_or(slope_hz, hz_ref) / hz_ref)}


def depth_mm(peak_ue: float, speed_mps: float, static_load_kN: float | None, params: FlatParams, *,
             impact_hz: float | None = None, slope_hz: float | None = None,
             sleeper_cosine: float | None = None) -> float:
    """Flat depth (mm): :func:`flat_size`'s, same arguments."""
    return flat_size(peak_ue, speed_mps, static_load_kN, params, impact_hz=impact_hz, slope_hz=slope_hz,
                     sleeper_cosine=sleeper_cosine).depth_mm


def flat_length_mm(depth: float, diameter_m: float, kind: Literal["fresh", "rounded"] | None) -> float:
    """Length (mm) of a flat of ``depth`` mm on a wheel of ``diameter_m``: the chord
    (:func:`chord_length_mm`) for a fresh flat or one of unknown kind, L = 4 sqrt(R d) for a
    rounded one (d = L^2 / (16 R), the simulator's and seed 001's rounded flat)."""
    if kind == "rounded":
        return float(4.0 * np.sqrt(diameter_m * 500.0 * depth))
    return chord_length_mm(depth, diameter_m)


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
