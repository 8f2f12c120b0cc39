"""Usable grating columns of a wheel window and the wheel's position over time.

The wheel's position is a straight line ``x(t)`` fitted through the times the wheel is over
each foot grating (the rail-foot strain peaks there); with fewer than three clear peaks the
window header's centre time and speed are used instead.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from schemas.layout import Layout
from schemas.messages import WheelWindow

_PEAK_SEARCH_M = 0.5  # half-width of the search around the header's prediction, m of travel
_PEAK_FIT_M = 0.05  # half-width of the parabola fitted to the strain peak, m of travel
_MAX_SPEED_DISAGREEMENT = 0.1  # fitted speed differing more than this from the header is not trusted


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


def group_times(window: WheelWindow, group: str) -> np.ndarray:
    """Sample times, s, of one group of a window, shape (frame_count,)."""
    g = next(g for g in window.header.groups if g.group == group)
    return g.t0_s + np.arange(g.frame_count) / g.rate_hz


def usable_columns(window: WheelWindow, group: str, excluded: set[str], max_lost_fraction: float,
                   max_lost_run_s: float) -> dict[str, np.ndarray]:
    """Strain of each usable grating of a group, lost peaks bridged by linear interpolation.

    Returns
    -------
    dict
        sensor id -> strain, microstrain, shape (frame_count,).  Gratings in ``excluded``,
        or with too many or too long runs of lost peaks, are left out.
    """
    g = next((g for g in window.header.groups if g.group == group), None)
    if g is None or g.frame_count < 2:
        return {}
    data = np.asarray(window.strain_ue[group], dtype=float)
    max_run = int(np.floor(max_lost_run_s * g.rate_hz))
    index = np.arange(g.frame_count)
    any_lost = ~np.isfinite(data).all(axis=0)
    out: dict[str, np.ndarray] = {}
    for j, sid in enumerate(g.sensor_ids):
        if sid in excluded:
            continue
        column = data[:, j]
        if not any_lost[j]:
            out[sid] = column
            continue
        lost = ~np.isfinite(column)
        if lost.mean() > max_lost_fraction or lost.all() or _longest_run(lost) > max_run:
            continue
        out[sid] = np.interp(index, index[~lost], column[~lost])
    return out


def _longest_run(mask: np.ndarray) -> int:
    padded = np.concatenate([[0], mask.astype(np.int8), [0]])
    edges = np.flatnonzero(np.diff(padded))
    return int((edges[1::2] - edges[::2]).max()) if edges.size else 0


def _peak_time(t: np.ndarray, strain: np.ndarray, t_pred: float, speed_mps: float) -> float | None:
    near = np.abs(t - t_pred) <= _PEAK_SEARCH_M / speed_mps
    if near.sum() < 5:
        return None
    tn, sn = t[near], strain[near]
    if -sn.min() > sn.max():
        sn = -sn
    k = int(np.argmax(sn))
    half = int((_PEAK_FIT_M / speed_mps) / (tn[1] - tn[0]))
    if half < 1 or k < half or k + half >= len(tn):
        return None
    # Least-squares parabola over equally spaced samples u = -half..half, in closed form.
    u = np.arange(-half, half + 1, dtype=float)
    y = sn[k - half:k + half + 1]
    centred = u ** 2 - np.mean(u ** 2)
    a = np.dot(centred, y) / np.dot(centred, centred)
    b = np.dot(u, y) / np.dot(u, u)
    if a >= 0:
        return None
    vertex = -b / (2 * a)
    return float(tn[k] + vertex * (tn[1] - tn[0])) if abs(vertex) <= half else None


def wheel_track(layout: Layout, window: WheelWindow, foot: dict[str, np.ndarray],
                foot_times_s: np.ndarray) -> WheelTrack | None:
    """Fit the wheel's position line from its foot-grating peaks.

    ``foot`` holds the usable foot columns sampled at ``foot_times_s``.  Returns None when
    the header has no usable speed.
    """
    h = window.header
    if not (np.isfinite(h.speed_kmh) and h.speed_kmh > 0):
        return None
    speed = h.speed_kmh / 3.6
    sign = 1.0 if h.direction == "+x" else -1.0
    foot_x = {s.id: s.x_m for s in layout.sensors if s.rail == h.rail and s.mount == "foot"}
    x_mid = (min(foot_x.values()) + max(foot_x.values())) / 2 if foot_x else 0.0
    header_track = WheelTrack(h.t_center_s, x_mid, speed, sign, "header")
    if not foot:
        return header_track
    t = foot_times_s
    xs, ts = [], []
    for sid, column in foot.items():
        if sid in foot_x:
            tp = _peak_time(t, column, header_track.time_over(foot_x[sid]), speed)
            if tp is not None:
                xs.append(foot_x[sid])
                ts.append(tp)
    if len(xs) < 3:
        return header_track
    xs_a, ts_a = np.array(xs), np.array(ts)
    keep = np.ones(len(xs_a), bool)
    for _ in range(2):  # refit once without peaks that a neighbouring axle pulled aside
        slope, intercept = np.polyfit(xs_a[keep], ts_a[keep], 1)
        residual = np.abs(ts_a - (intercept + slope * xs_a))
        spread = max(1.4826 * np.median(residual[keep]), 1e-4)
        keep = residual <= 4 * spread
        if keep.sum() < 3:
            return header_track
    fitted_speed = 1.0 / abs(slope)
    if slope * sign <= 0 or abs(fitted_speed / speed - 1) > _MAX_SPEED_DISAGREEMENT:
        warnings.warn(f"axle {h.axle_index} {h.side}: foot peaks give {fitted_speed * 3.6:.1f} km/h against "
                      f"the header's {h.speed_kmh:.1f} km/h; using the header", stacklevel=2)
        return header_track
    return WheelTrack(float(intercept + slope * x_mid), x_mid, fitted_speed, sign, "foot_peaks")
