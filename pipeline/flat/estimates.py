"""Flat size and impact force from a confirmed hit's anomaly.

The calibration is empirical, fitted by ``bench/flat_calibrate.py`` to simulated flats of
known depth at known speed (the simulator's Hertz-contact wheel on the discrete-support
rail), in the two-step spirit of seed 001 (flat size <-> impact force per speed):

    ln d = c0 + c1 ln A + c2 ln v + c3 ln(P / P_ref)
                        (d in mm, A peak anomaly in microstrain, v in m/s, P static wheel load)
    P_max - P_static = k0 + k1 A         (kN)

A is the largest normalised-strain excursion of the hit on any grating, which is the one
nearest the impact (never more than half the 0.15 m pitch away); P is the wheel's estimated
static load (a lighter wheel strikes a flat of the same depth more weakly), P_ref 70 kN.
The depth fit uses fresh and rounded flats together (bench/flat_calibrate.py: an EMU car,
an empty and a loaded freight wagon, 0.1-0.35 mm at 15-110 km/h): the peak anomaly does not
tell the kinds apart, so the depth is their compromise, assuming neither relation; on the
calibration set the median depth error is 15 % for fresh and 18 % for rounded flats (80 %
within 30 %).  Length assumes the fresh (chord) relation d = R - sqrt(R^2 - L^2/4) ~ L^2/(8R);
a rounded flat of the same depth is sqrt(2) longer (d = L^2 / (16 R)).  The impact-force
model was fitted on fresh flats on EMU cars at 10-50 km/h (RMS 13 kN there).
"""

from __future__ import annotations

import numpy as np

from pipeline.flat.params import FlatParams


def depth_mm(peak_ue: float, speed_mps: float, static_load_kN: float | None, params: FlatParams) -> float:
    """Flat depth (mm) from the hit's peak anomaly, the wheel speed and its static load.

    Parameters
    ----------
    peak_ue : float
        Peak anomaly of the hit, microstrain.
    speed_mps : float
        Wheel speed, m/s.
    static_load_kN : float or None
        Quasi-static wheel load, kN; None takes the reference load (no load correction).
    params : FlatParams
    """
    c0, c1, c2 = params.depth_coefficients
    load = static_load_kN if static_load_kN else params.depth_reference_load_kN
    return float(np.exp(c0 + c1 * np.log(peak_ue) + c2 * np.log(speed_mps)
                        + params.depth_load_exponent * np.log(load / params.depth_reference_load_kN)))


def chord_length_mm(depth: float, diameter_m: float) -> float:
    """Length (mm) of a fresh flat (chord) of ``depth`` mm on a wheel of ``diameter_m``.

    L = 2 sqrt(2 R d - d^2), the exact chord of a circle of radius R at depth d.
    """
    radius_mm = diameter_m * 500.0
    return float(2.0 * np.sqrt(max(2.0 * radius_mm * depth - depth * depth, 0.0)))


def impact_kN(static_load_kN: float, peak_ue: float, params: FlatParams) -> float:
    """Peak wheel-rail force (kN) of the hit."""
    k0, k1 = params.impact_coefficients
    return float(static_load_kN + k0 + k1 * peak_ue)
