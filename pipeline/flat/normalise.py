"""Ideal round-wheel response fused over a passage's wheels, and the normalised strain.

After the high-pass, a round wheel still leaves a residual at every grating: the kink of
the influence line under the wheel and the bay's support pattern.  It is the same shape
along u (wheel distance past the grating) for every wheel, scaled by the wheel's load, and
the cut-off fixed along the rail keeps it the same at every speed.  Per grating, the median
over the rail's wheels of residual / static load against u is that ideal response (a flat
hits one wheel at one u and does not move the median); subtracting it, scaled by each
wheel's own load, leaves the normalised strain of thesis Eq. 5.1.
"""

from __future__ import annotations

import warnings

import numpy as np

from pipeline.flat.wheel import PreparedWheel


def fuse_ideal_responses(wheels: list[PreparedWheel], own_zone_m: float,
                         min_wheels: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Ideal high-pass residual per kN of every grating seen by at least ``min_wheels`` wheels.

    Parameters
    ----------
    wheels : list of PreparedWheel
        Wheels of one rail in one passage.
    own_zone_m : float
        Half-length (m) of the grid in u.
    min_wheels : int

    Returns
    -------
    dict of grating id to (grid_m, ideal_ue_per_kN)
        Each of shape (n_grid,); u grid in metres, residual in microstrain per kN.
    """
    loaded = [w for w in wheels if np.isfinite(w.static_load_kN) and w.static_load_kN > 0]
    if not loaded:
        return {}
    step = min(w.speed_mps for w in loaded) / max(w.rate_hz for w in loaded)
    grid = np.arange(-own_zone_m, own_zone_m + 0.5 * step, step)
    curves: dict[str, list[np.ndarray]] = {}
    for w in loaded:
        for j, gid in enumerate(w.grating_ids):
            curves.setdefault(gid, []).append(
                np.interp(grid, w.u_m[:, j], w.residual_ue[:, j] / w.static_load_kN,
                          left=np.nan, right=np.nan))
    ideal = {}
    for gid, stack in curves.items():
        if len(stack) < min_wheels:
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns stay NaN
            median = np.nanmedian(np.vstack(stack), axis=0)
        ideal[gid] = (grid, median)
    return ideal


def normalised_strain(wheel: PreparedWheel, ideal: dict[str, tuple[np.ndarray, np.ndarray]],
                      own_zone_m: float) -> np.ndarray:
    """Normalised strain of one wheel, shape (n_t, n_g); NaN outside its own zone and where lost.

    Gratings without an ideal response keep the plain high-pass residual.
    """
    y = wheel.residual_ue.copy()
    for j, gid in enumerate(wheel.grating_ids):
        if gid in ideal and np.isfinite(wheel.static_load_kN):
            grid, curve = ideal[gid]
            y[:, j] -= wheel.static_load_kN * np.interp(wheel.u_m[:, j], grid, curve)
    y[np.abs(wheel.u_m) > own_zone_m] = np.nan
    return y
