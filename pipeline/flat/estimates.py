"""Flat size and impact force from a confirmed hit's anomaly.

The calibration is empirical, fitted by ``bench/flat_calibrate.py`` to simulated flats of
known depth at known speed (the simulator's Hertz-contact wheel on the discrete-support
rail), in the two-step spirit of seed 001 (flat size <-> impact force per speed):

    ln d = c0 + c1 ln A + c2 ln v        (d in mm, A peak anomaly in microstrain, v in m/s)
    P_max - P_static = k0 + k1 A         (kN)

A is the largest normalised-strain excursion of the hit on any grating, which is the one
nearest the impact (never more than half the 0.15 m pitch away).  The fit uses fresh
(sharp-chord) flats, the simulator's default and the blind test's, so length follows from
depth by the chord relation d = R - sqrt(R^2 - L^2/4) ~ L^2 / (8 R); a rounded flat of the
same depth is sqrt(2) longer (d = L^2 / (16 R)) and gives a smaller anomaly, so its depth
is underestimated.  On the calibration set (bench/flat_calibrate.py, 30 flats of 0.05-0.4 mm
at 10-50 km/h) the median depth error is 8 % and the impact-force RMS error 13 kN.
"""

from __future__ import annotations

import numpy as np

from pipeline.flat.params import FlatParams


def depth_mm(peak_ue: float, speed_mps: float, params: FlatParams) -> float:
    """Flat depth (mm) from the hit's peak anomaly (microstrain) and the wheel speed (m/s)."""
    c0, c1, c2 = params.depth_coefficients
    return float(np.exp(c0 + c1 * np.log(peak_ue) + c2 * np.log(speed_mps)))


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
