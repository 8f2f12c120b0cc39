"""Flat size and impact force from a confirmed hit's anomaly.

The calibration is empirical, fitted by ``bench/flat_calibrate.py`` to simulated flats of
known depth at known speed (the simulator's Hertz-contact wheel on the discrete-support
rail), in the two-step spirit of seed 001 (flat size <-> impact force per speed):

    ln d = c0 + c1 ln A + c2 ln v        (d in mm, A peak anomaly in microstrain, v in m/s)
    P_max - P_static = k0 + k1 A         (kN)

A is the largest normalised-strain excursion of the hit on any grating, which is the one
nearest the impact (never more than half the 0.15 m pitch away).  Length follows from
depth by the rounded-flat relation d = L^2 / (16 R) (seeds 001 and 003: service flats are
rounded, a fresh chord d = L^2 / (8 R) is the rare case).
"""

from __future__ import annotations

import numpy as np

from pipeline.flat.params import FlatParams


def depth_mm(peak_ue: float, speed_mps: float, params: FlatParams) -> float:
    """Flat depth (mm) from the hit's peak anomaly (microstrain) and the wheel speed (m/s)."""
    c0, c1, c2 = params.depth_coefficients
    return float(np.exp(c0 + c1 * np.log(peak_ue) + c2 * np.log(speed_mps)))


def rounded_length_mm(depth: float, diameter_m: float) -> float:
    """Length (mm) of a rounded flat of ``depth`` mm on a wheel of ``diameter_m``: L = sqrt(16 R d)."""
    return float(np.sqrt(16.0 * diameter_m * 500.0 * depth))


def impact_kN(static_load_kN: float, peak_ue: float, params: FlatParams) -> float:
    """Peak wheel-rail force (kN) of the hit."""
    k0, k1 = params.impact_coefficients
    return float(static_load_kN + k0 + k1 * peak_ue)
