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

from pipeline.polygon.robust import nanmedian_columns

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


def fit_channels(signals_ue: list[np.ndarray], x_m: np.ndarray, channel_x_m: list[float], half_window_m: float,
                 groups: list[list[int]], min_template_wheels: int) -> list[ChannelFit]:
    """Template, fit and residual of several channels for every wheel, in one batch.

    Parameters
    ----------
    signals_ue : list of ndarray, each shape (n_wheels, n_x)
        Each channel's strain on the position grid, NaN where unknown.
    x_m : ndarray, shape (n_x,)
        Position grid, m (uniform).
    channel_x_m : list of float
        Where each channel sits, m; its analysis window must lie on the grid.
    half_window_m : float
        Half length of the analysis window, m.
    groups : list of list of int
        Rows of alike wheels; each set gets its own template per channel.
    min_template_wheels : int
        Fewest wheels with a complete window for a template.

    Returns
    -------
    list of ChannelFit
        One per channel; rows of wheels without a fit (incomplete window, too few alike
        wheels) are NaN.
    """
    spacing = float(x_m[1] - x_m[0])
    length = int(round(2 * half_window_m / spacing)) + 1
    starts = np.array([analysis_window(x_m, x, half_window_m).start for x in channel_x_m])
    if (starts + length > x_m.size).any():
        raise ValueError("an analysis window runs past the position grid")
    index = starts[:, None] + np.arange(length)  # (n_ch, n_win)
    stack = np.stack(signals_ue, axis=1)  # (n_wheels, n_ch, n_x)
    data = np.take_along_axis(stack, np.broadcast_to(index, (stack.shape[0],) + index.shape), axis=2)
    xi = x_m[index] - np.asarray(channel_x_m)[:, None]
    central = np.where(np.abs(xi) <= _PEAK_ZONE_M, np.nan_to_num(data), 0.0)
    signed_peak = np.take_along_axis(central, np.argmax(np.abs(central), axis=2)[..., None], axis=2)[..., 0]
    complete = np.isfinite(data).all(axis=2) & (signed_peak != 0)  # (n_wheels, n_ch)
    residual = np.full(data.shape, np.nan)
    quasi_static = np.full(data.shape, np.nan)
    peak = np.full(complete.shape, np.nan)
    for group in groups:
        rows = np.asarray(group, dtype=int)
        ok = complete[rows]  # (n_rows, n_ch)
        with np.errstate(invalid="ignore", divide="ignore"):
            unit = np.where(ok[..., None], data[rows] / signed_peak[rows, :, None], np.nan)
        count = np.repeat(ok.sum(axis=0), length)
        template = nanmedian_columns(unit.reshape(len(rows), -1), count).reshape(len(channel_x_m), length)
        usable = ok & (ok.sum(axis=0) >= min_template_wheels)[None]
        if not usable.any():
            continue
        template = np.nan_to_num(template)
        design = np.stack([template, np.gradient(template, spacing, axis=1), np.ones_like(template)], axis=2)
        normal = np.einsum("cli,clj->cij", design, design)  # (n_ch, 3, 3)
        normal[~usable.any(axis=0)] = np.eye(3)  # channels without a template: any solvable system
        y = np.where(usable[..., None], data[rows], 0.0)
        coefficients = np.linalg.solve(normal[None], np.einsum("cli,rcl->rci", design, y)[..., None])[..., 0]
        fitted = np.einsum("cli,rci->rcl", design, coefficients)
        quasi = coefficients[..., :1] * template[None]
        target = rows[:, None], np.arange(len(channel_x_m))[None]
        residual[target] = np.where(usable[..., None], data[rows] - fitted, np.nan)
        quasi_static[target] = np.where(usable[..., None], quasi, np.nan)
        peak[target] = np.where(usable, np.abs(coefficients[..., 0]) * np.abs(template).max(axis=1)[None], np.nan)
    return [ChannelFit(slice(int(a), int(a) + length), residual[:, c], quasi_static[:, c], peak[:, c])
            for c, a in enumerate(starts)]

