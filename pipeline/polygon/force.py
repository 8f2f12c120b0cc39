"""The wheel's dynamic force along the foot array, from all of its gratings at once.

A foot grating ``s`` reads ``eps_s = sum_w P_w(t) g_s(x_w(t))`` (quasi-static influence
line ``g_s``, valid well below the rail's pinned-pinned frequency).  With the round-wheel
fit ``a_s T_s = Q g_s`` of every grating, the dynamic residual of the wheel's own passage
is ``r_s = (p / Q) a_s T_s`` where ``p = P - Q``.  The least-squares estimate from the
gratings within ``reach_m`` of the wheel (the main lobe of the bending influence line, where
the bogie mate 2.5 m away barely registers) is::

    p(x) / Q = sum_s a_s T_s(x - x_s) r_s(x) / sum_s (a_s T_s(x - x_s))^2

This undoes the influence line's modulation that splits a single grating's polygon line
into sidebands, and spans the whole array (3.3 m of tread, 1.15 revolutions of a 0.92 m
wheel) instead of one grating's 2.5 m window, so each order lands in its own band.
"""

from __future__ import annotations

import numpy as np

from pipeline.polygon.quasi_static import ChannelFit


def dynamic_force_fraction(fits: list[ChannelFit], grating_x_m: np.ndarray, x_m: np.ndarray,
                           reach_m: float, span: slice, min_weight_fraction: float, min_coverage: float
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Dynamic wheel force over static load, ``p / Q``, along the array for every wheel.

    Parameters
    ----------
    fits : list of ChannelFit
        One per foot grating of the rail (rows = wheels).
    grating_x_m : ndarray, shape (n_gratings,)
        Grating positions, m.
    x_m : ndarray, shape (n_x,)
        Position grid, m.
    reach_m : float
        Gratings farther than this from the wheel get no weight, m.
    span : slice
        Grid points where the force is wanted.
    min_weight_fraction : float
        Where a wheel's total weight (lost gratings) falls below this fraction of its median
        weight over the span, its force is not measured there (set to 0).
    min_coverage : float
        Fewest fraction of the span that must be measured, else the wheel's row is NaN.

    Returns
    -------
    force : ndarray, shape (n_wheels, span length)
        Dimensionless ``p / Q``, 0 where not measured; rows NaN where not measurable.
    coverage : ndarray, shape (n_wheels,)
        Measured fraction of the span (a band RMS over the span is low by its square root).
    """
    n_wheels = fits[0].residual_ue.shape[0]
    points = x_m[span]
    numerator = np.zeros((n_wheels, points.size))
    weight = np.zeros((n_wheels, points.size))
    offset = span.start
    for fit, x_s in zip(fits, grating_x_m):
        lo = max(fit.window.start, offset)
        hi = min(fit.window.stop, span.stop)
        near = np.abs(x_m[lo:hi] - x_s) <= reach_m
        if hi <= lo or not near.any():
            continue
        cols = np.arange(lo, hi)[near]
        w = fit.quasi_static_ue[:, cols - fit.window.start]
        r = fit.residual_ue[:, cols - fit.window.start]
        usable = np.isfinite(w) & np.isfinite(r)
        numerator[:, cols - offset] += np.where(usable, w * r, 0.0)
        weight[:, cols - offset] += np.where(usable, w * w, 0.0)
    typical = np.median(weight, axis=1, keepdims=True)
    measured = (weight >= min_weight_fraction * typical) & (typical > 0)
    force = np.divide(numerator, weight, out=np.zeros_like(numerator), where=measured)
    coverage = measured.mean(axis=1)
    force[coverage < min_coverage] = np.nan
    return force, coverage
