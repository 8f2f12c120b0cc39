"""Usable grating strain of a wheel window and the wheel's position over time.

The wheel's position is the straight line the segmentation put in the window header (its
time over the middle of the foot array and its speed, fitted there over all foot gratings);
the round-wheel fit's misalignment term absorbs the millimetres it may be off.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.layout import Layout
from schemas.messages import WheelWindow


@dataclass(frozen=True)
class WheelTrack:
    """Where the wheel is: it is over ``x`` at ``t_ref_s + sign * (x - x_ref_m) / speed_mps``."""

    t_ref_s: float
    x_ref_m: float
    speed_mps: float
    sign: float
    source: str

    def time_over(self, x_m: float) -> float:
        """Time, s, at which the wheel is over position ``x_m``."""
        return self.t_ref_s + self.sign * (x_m - self.x_ref_m) / self.speed_mps


def usable_strain(window: WheelWindow, group: str, excluded: set[str], max_lost_fraction: float,
                  max_lost_run_s: float) -> np.ndarray | None:
    """Strain of a group's gratings, lost peaks bridged by linear interpolation.

    Returns
    -------
    ndarray or None
        Shape (frame_count, n_sensors) in the window's sensor order, microstrain; columns of
        gratings in ``excluded``, or with too many or too long runs of lost peaks, are NaN.
        None if the window lacks the group.
    """
    g = next((g for g in window.header.groups if g.group == group), None)
    if g is None or g.frame_count < 2:
        return None
    data = np.asarray(window.strain_ue[group], dtype=float)
    drop = np.array([sid in excluded for sid in g.sensor_ids])
    lost_any = ~np.isfinite(data).all(axis=0)
    if not (drop.any() or lost_any.any()):
        return data
    data = data.copy()
    max_run = int(np.floor(max_lost_run_s * g.rate_hz))
    index = np.arange(g.frame_count)
    for j in np.flatnonzero(lost_any & ~drop):
        lost = ~np.isfinite(data[:, j])
        if lost.mean() > max_lost_fraction or lost.all() or _longest_run(lost) > max_run:
            drop[j] = True
        else:
            data[:, j] = np.interp(index, index[~lost], data[~lost, j])
    data[:, drop] = np.nan
    return data


def _longest_run(mask: np.ndarray) -> int:
    padded = np.concatenate([[0], mask.astype(np.int8), [0]])
    edges = np.flatnonzero(np.diff(padded))
    return int((edges[1::2] - edges[::2]).max()) if edges.size else 0


def wheel_track(layout: Layout, window: WheelWindow) -> WheelTrack | None:
    """The wheel's position line from the window header: over the middle of the rail's foot
    array at ``t_center_s``, moving at ``speed_kmh`` in ``direction``.  None when the header
    has no usable speed."""
    h = window.header
    if not (np.isfinite(h.speed_kmh) and h.speed_kmh > 0):
        return None
    foot_x = [s.x_m for s in layout.sensors if s.rail == h.rail and s.mount == "foot"]
    x_mid = (min(foot_x) + max(foot_x)) / 2 if foot_x else 0.0
    return WheelTrack(h.t_center_s, x_mid, h.speed_kmh / 3.6, 1.0 if h.direction == "+x" else -1.0, "header")
