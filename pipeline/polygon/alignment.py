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


def _peak_times(t0_s: float, rate_hz: float, strain: np.ndarray, t_pred_s: np.ndarray,
                speed_mps: float) -> np.ndarray:
    """Time of each grating's strain peak near its predicted time, NaN where unclear.

    ``strain``: shape (n, n_gratings), sampled at ``t0_s + k / rate_hz``; ``t_pred_s``:
    shape (n_gratings,).  The peak (of ``-strain`` for a mostly compressive column) is the
    vertex of a least-squares parabola through the samples within ``_PEAK_FIT_M`` of travel
    of the largest sample.
    """
    n, n_gratings = strain.shape
    search = int(_PEAK_SEARCH_M / speed_mps * rate_hz)
    half = int(_PEAK_FIT_M / speed_mps * rate_hz)
    if half < 1 or n < 5:
        return np.full(n_gratings, np.nan)
    centre = np.rint((t_pred_s - t0_s) * rate_hz).astype(int)
    index = centre[:, None] + np.arange(-search, search + 1)  # (n_gratings, n_search)
    inside = (index >= 0) & (index < n)
    columns = np.arange(n_gratings)[:, None]
    segment = np.where(inside, strain[np.clip(index, 0, n - 1), columns], np.nan)
    if np.isnan(segment).all():
        return np.full(n_gratings, np.nan)
    with warnings.catch_warnings():  # a grating with no sample in its search range is all-NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        flip = -np.nanmin(segment, axis=1) > np.nanmax(segment, axis=1)
    segment = np.where(flip[:, None], -segment, segment)
    k = np.argmax(np.nan_to_num(segment, nan=-np.inf), axis=1)
    # Least-squares parabola over equally spaced samples u = -half..half, in closed form.
    u = np.arange(-half, half + 1, dtype=float)
    near = np.clip(k[:, None] + u.astype(int), 0, segment.shape[1] - 1)
    y = segment[columns, near]
    centred = u ** 2 - np.mean(u ** 2)
    a = y @ centred / np.dot(centred, centred)
    b = y @ u / np.dot(u, u)
    with np.errstate(divide="ignore", invalid="ignore"):
        vertex = -b / (2 * a)
    ok = ((k >= half) & (k + half < segment.shape[1]) & np.isfinite(y).all(axis=1) & (a < 0)
          & (np.abs(vertex) <= half) & inside[columns[:, 0], k])
    times = t0_s + (index[columns[:, 0], k] + vertex) / rate_hz
    return np.where(ok, times, np.nan)


def _line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Least-squares slope and intercept of y against x."""
    xm, ym = x.mean(), y.mean()
    slope = float(np.dot(x - xm, y - ym) / np.dot(x - xm, x - xm))
    return slope, float(ym - slope * xm)


def wheel_track(layout: Layout, window: WheelWindow, foot_strain: np.ndarray | None, foot_t0_s: float,
                foot_rate_hz: float) -> WheelTrack | None:
    """Fit the wheel's position line from its foot-grating peaks.

    ``foot_strain``: the foot group's usable strain (:func:`usable_strain`), sampled at
    ``foot_t0_s + k / foot_rate_hz``.  Returns None when the header has no usable speed.
    """
    h = window.header
    if not (np.isfinite(h.speed_kmh) and h.speed_kmh > 0):
        return None
    speed = h.speed_kmh / 3.6
    sign = 1.0 if h.direction == "+x" else -1.0
    foot_x = {s.id: s.x_m for s in layout.sensors if s.rail == h.rail and s.mount == "foot"}
    x_mid = (min(foot_x.values()) + max(foot_x.values())) / 2 if foot_x else 0.0
    header_track = WheelTrack(h.t_center_s, x_mid, speed, sign, "header")
    group = next((g for g in h.groups if g.sensor_ids and g.sensor_ids[0] in foot_x), None)
    if foot_strain is None or group is None:
        return header_track
    columns = [j for j, sid in enumerate(group.sensor_ids) if sid in foot_x and np.isfinite(foot_strain[0, j])]
    if len(columns) < 3:
        return header_track
    x_g = np.array([foot_x[group.sensor_ids[j]] for j in columns])
    peaks = _peak_times(foot_t0_s, foot_rate_hz, foot_strain[:, columns], header_track.time_over(x_g), speed)
    found = np.isfinite(peaks)
    if found.sum() < 3:
        return header_track
    xs_a, ts_a = x_g[found], peaks[found]
    keep = np.ones(len(xs_a), bool)
    for _ in range(2):  # refit once without peaks that a neighbouring axle pulled aside
        slope, intercept = _line(xs_a[keep], ts_a[keep])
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
