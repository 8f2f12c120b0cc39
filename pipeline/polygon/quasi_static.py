"""Removing the quasi-static response: the round-wheel template (notes section 4.2).

Every wheel of a train bends the rail the same way up to its load; what a polygon adds is a
small dynamic part.  Per channel, the windows of a set of alike wheels (same neighbouring
axles) are taken on the shared position grid, scaled to a unit peak, and their median is
the round-wheel template ``T``.  Each wheel is then fitted by ``a T + b T' + c`` (load,
residual misalignment, offset) over the channel's analysis window; the residual is its
dynamic response, ``a T`` its quasi-static response.  All wheels of a set are fitted in one
least-squares solve.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_PEAK_ZONE_M = 0.1  # the quasi-static peak is looked for within this travel of the channel, m


@dataclass(frozen=True)
class ChannelFit:
    """One channel's analysis window for every wheel of a rail.

    ``window``: slice of the position grid (|x - x_channel| <= half window).  Arrays have
    shape (n_wheels, n_window) or (n_wheels,); rows of wheels without a fit are NaN.
    """

    window: slice
    residual_ue: np.ndarray
    quasi_static_ue: np.ndarray
    peak_ue: np.ndarray


def analysis_window(x_m: np.ndarray, channel_x_m: float, half_window_m: float) -> slice:
    """Grid slice within ``half_window_m`` of the channel."""
    inside = np.flatnonzero(np.abs(x_m - channel_x_m) <= half_window_m + 1e-9)
    return slice(int(inside[0]), int(inside[-1]) + 1)


def fit_channel(signal_ue: np.ndarray, x_m: np.ndarray, channel_x_m: float, half_window_m: float,
                groups: list[list[int]], min_template_wheels: int) -> ChannelFit:
    """Template, fit and residual of one channel for every wheel.

    Parameters
    ----------
    signal_ue : ndarray, shape (n_wheels, n_x)
        The channel's strain on the position grid, NaN where unknown.
    x_m : ndarray, shape (n_x,)
        Position grid, m.
    channel_x_m : float
        Where the channel sits, m.
    half_window_m : float
        Half length of the analysis window, m.
    groups : list of list of int
        Rows of alike wheels; each set gets its own template.
    min_template_wheels : int
        Fewest wheels with a complete window for a template.
    """
    window = analysis_window(x_m, channel_x_m, half_window_m)
    data = signal_ue[:, window]
    xi = x_m[window] - channel_x_m
    zone = np.abs(xi) <= _PEAK_ZONE_M
    residual = np.full(data.shape, np.nan)
    quasi_static = np.full(data.shape, np.nan)
    peak = np.full(data.shape[0], np.nan)
    complete = np.isfinite(data).all(axis=1)
    central = np.where(zone, np.nan_to_num(data), 0.0)
    k = np.argmax(np.abs(central), axis=1)
    signed_peak = central[np.arange(len(data)), k]
    complete &= signed_peak != 0
    spacing = float(x_m[1] - x_m[0])
    for group in groups:
        rows = np.array([i for i in group if complete[i]], dtype=int)
        if rows.size < min_template_wheels:
            continue
        unit = data[rows] / signed_peak[rows, None]
        template = np.median(unit, axis=0)
        design = np.column_stack([template, np.gradient(template, spacing), np.ones_like(template)])
        coefficients, *_ = np.linalg.lstsq(design, data[rows].T, rcond=None)  # (3, n_rows)
        quasi = np.outer(coefficients[0], template)
        residual[rows] = data[rows] - (design @ coefficients).T
        quasi_static[rows] = quasi
        peak[rows] = np.abs(coefficients[0]) * np.max(np.abs(template))
    return ChannelFit(window, residual, quasi_static, peak)

