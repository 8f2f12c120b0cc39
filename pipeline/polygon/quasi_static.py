"""Removing the quasi-static response: the round-wheel template (notes section 4.2).

Every wheel of a train bends the rail the same way up to its load; what a polygon adds is a
small dynamic part.  Per channel, the windows of all wheels on the rail are put on one axis,
the wheel's travel past the channel ``xi`` (m, positive once the wheel has passed), scaled
to a unit peak and pooled; the running median of the pooled samples is the round-wheel
template.  Pooling wheels with different sampling phases samples the template far more
finely than one window does, so the sharp cusp under the load (whose 1/f^2 spectrum would
otherwise leak into the order bands) is removed too.  Each wheel is then fitted by
``a T(xi) + b T'(xi) + c`` (load, residual misalignment, offset) and the residual is its
dynamic response.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import median_filter

_PEAK_ZONE_M = 0.1  # the quasi-static peak is looked for within this travel of the channel, m


@dataclass(frozen=True)
class ChannelWindow:
    """One channel's analysis window for one wheel.

    ``xi_m`` and ``strain_ue`` have shape (n,); ``rate_hz`` is the sample rate and
    ``spacing_m`` the travel between samples.
    """

    xi_m: np.ndarray
    strain_ue: np.ndarray
    rate_hz: float
    spacing_m: float

    def unit_peak(self) -> np.ndarray | None:
        """Strain divided by its signed peak near ``xi = 0``; None if there is no peak."""
        zone = np.abs(self.xi_m) <= _PEAK_ZONE_M
        if not zone.any():
            return None
        central = self.strain_ue[zone]
        peak = central[np.argmax(np.abs(central))]
        return self.strain_ue / peak if peak != 0 else None


def cut_window(times_s: np.ndarray, strain_ue: np.ndarray, t_over_s: float, speed_mps: float,
               rate_hz: float, half_window_m: float) -> ChannelWindow | None:
    """Samples within ``half_window_m`` of travel of the wheel being over the channel.

    Returns None when the wheel window does not cover the whole analysis window.
    """
    xi = speed_mps * (times_s - t_over_s)
    spacing = speed_mps / rate_hz
    if xi[0] > -half_window_m + spacing or xi[-1] < half_window_m - spacing:
        return None
    inside = np.abs(xi) <= half_window_m
    return ChannelWindow(xi[inside], strain_ue[inside], rate_hz, spacing)


@dataclass(frozen=True)
class Template:
    """Round-wheel response of one channel on a uniform grid of travel ``xi_m``, unit peak."""

    xi_m: np.ndarray
    shape: np.ndarray
    slope: np.ndarray

    def design(self, xi: np.ndarray) -> np.ndarray:
        """Columns ``T(xi)``, ``T'(xi)``, ``1`` for the least-squares fit, shape (n, 3)."""
        return np.column_stack([np.interp(xi, self.xi_m, self.shape),
                                np.interp(xi, self.xi_m, self.slope),
                                np.ones_like(xi)])


def build_template(windows: list[ChannelWindow], shifts_m: np.ndarray | None = None) -> Template | None:
    """Running median of the pooled unit-peak windows of one channel.

    Parameters
    ----------
    windows : list of ChannelWindow
        One per wheel on the rail.
    shifts_m : ndarray, shape (len(windows),), optional
        Travel to subtract from each window's ``xi`` (misalignment found by a first fit).

    Returns
    -------
    Template or None
        None when fewer than two windows have a peak.
    """
    xs, ys = [], []
    for i, w in enumerate(windows):
        unit = w.unit_peak()
        if unit is not None:
            xs.append(w.xi_m - (0.0 if shifts_m is None else shifts_m[i]))
            ys.append(unit)
    if len(xs) < 2:
        return None
    xi = np.concatenate(xs)
    order = np.argsort(xi, kind="stable")
    xi, pooled = xi[order], np.concatenate(ys)[order]
    # The median over as many pooled samples as there are wheels spans about one sample
    # spacing of a single window and keeps the cusp sharp (a median preserves edges).
    size = len(xs) | 1
    median = median_filter(pooled, size=size, mode="nearest")
    spacing = float(np.median([w.spacing_m for w in windows]))
    grid = np.arange(xi[0], xi[-1] + spacing / 8, spacing / 4)
    shape = np.interp(grid, xi, median)
    # Slope over one native sample spacing: finer differences would only amplify jitter.
    slope = (np.interp(grid + spacing / 2, xi, median) - np.interp(grid - spacing / 2, xi, median)) / spacing
    return Template(grid, shape, slope)


def fit_template(window: ChannelWindow, template: Template) -> tuple[np.ndarray, float, float]:
    """Fit load, misalignment and offset of the template to one wheel's window.

    Returns
    -------
    residual : ndarray, shape (n,)
        Dynamic response, microstrain.
    quasi_static_peak_ue : float
        Peak magnitude of the fitted quasi-static response, microstrain (the PI denominator).
    shift_m : float
        Travel by which the wheel's window lags the template, m.
    """
    design = template.design(window.xi_m)
    coefficients = np.linalg.solve(design.T @ design, design.T @ window.strain_ue)
    residual = window.strain_ue - design @ coefficients
    load = coefficients[0]
    peak = abs(load) * float(np.max(np.abs(design[:, 0])))
    shift = -coefficients[1] / load if load != 0 else 0.0
    return residual, peak, float(shift)
