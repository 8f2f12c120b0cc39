"""One wheel's foot strain prepared for judging: timing, high-pass residual, static load.

Only a short stretch of each grating's record matters for a wheel: while the wheel is
within ``own_zone_m`` of the grating.  Each grating gets its own segment of the window,
centred on the wheel's crossing, so the filtering and everything after it touch about a
quarter of the window's samples.  Segments are high-passed circularly in one FFT pair;
the rows judged start :func:`~pipeline.flat.smoothing.impulse_response_half_length` from
either end, where the wrap-around no longer reaches.

The wheel's position is fitted from the data: with the wheel right over a grating the
quasi-static foot strain peaks, so the peak times of the low-passed strain against the
gratings' positions give the crossing line t(x) (speed and timing) more precisely than
the segmentation's axle time.  Every sample then gets the signed distance u (m, along
travel) of the wheel past its grating; the round-wheel response is a function of u only.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import scipy.fft

from schemas.layout import Layout
from schemas.messages import WheelWindow

from pipeline.flat.params import FlatParams
from pipeline.flat.smoothing import impulse_response_half_length, passes_for_wavelength, repeated_savgol_periodic

FOOT_GROUP = "foot"
CROSSING_SEARCH_M = 0.08
"""How far (m) the fitted crossing may lie from the one the window header predicts."""
MAX_SPEED_MISMATCH = 0.1
"""Largest relative difference between fitted and header speed; beyond it the peaks are
not the wheel's crossings (a neighbouring wheel, a stuck grating) and the header is used."""


@dataclass(frozen=True)
class PreparedWheel:
    """Foot-strain quantities of one wheel, one segment of the window per grating.

    Attributes
    ----------
    key : (int, str)
        (axle_index, side).
    rail : str
    grating_ids : tuple of str
        Usable gratings of the wheel's rail, in layout order, shape (n_g,).
    grating_x_m : ndarray, shape (n_g,)
        Their positions on the layout axis, m.
    direction : float
        +1 for travel towards +x, -1 towards -x.
    x_mid_m : float
        Middle of the rail's foot array on the layout axis, m.
    t0_s : float
        Time of the window's first sample, s.
    window_samples : int
        Samples n_t in the window.
    segment_start : ndarray of int, shape (n_g,)
        Window index of each grating's first segment sample.
    rate_hz : float
    speed_mps : float
        Fitted speed over the array, m/s.
    t_mid_s : float
        Fitted time the wheel passes the middle of the array, s.
    u_m : ndarray, shape (n_seg, n_g)
        Signed distance of the wheel past each grating (m, positive after the crossing).
    residual_ue : ndarray, shape (n_seg, n_g)
        Strain minus its repeated-S-G smooth (microstrain); NaN where the peak was lost.
    static_load_kN : float
        Median over gratings of the crossing strain divided by the influence peak.
    crossing_loads_kN : ndarray, shape (n_g,)
        Load seen by each grating at its crossing (raw strain / influence peak), kN.
    passes : int
        Savitzky-Golay passes m used for the high-pass.
    excluded : dict of str to str
        Gratings of the rail left out, with the reason.
    """

    key: tuple[int, str]
    rail: str
    grating_ids: tuple[str, ...]
    grating_x_m: np.ndarray
    direction: float
    x_mid_m: float
    t0_s: float
    window_samples: int
    segment_start: np.ndarray
    rate_hz: float
    speed_mps: float
    t_mid_s: float
    u_m: np.ndarray
    residual_ue: np.ndarray
    static_load_kN: float
    crossing_loads_kN: np.ndarray
    passes: int
    excluded: dict[str, str]

    def time_s(self, window_index: int) -> float:
        """Time (s) of a window sample."""
        return self.t0_s + window_index / self.rate_hz

    def position_m(self, t_s: float) -> float:
        """Wheel position on the layout axis (m) at time ``t_s``."""
        return self.x_mid_m + self.direction * self.speed_mps * (t_s - self.t_mid_s)


def influence_peak(offsets_m: np.ndarray, params: FlatParams) -> np.ndarray:
    """Foot strain per kN (microstrain/kN) with the wheel over a grating at ``offsets_m`` from a sleeper."""
    table = np.array(params.influence_peak_ue_per_kN, dtype=float)
    return np.interp(offsets_m, table[:, 0], table[:, 1])


def sleeper_offsets(x_m: np.ndarray, sleepers_x_m: list[float]) -> np.ndarray:
    """Distance (m) of each position from its nearest sleeper."""
    sleepers = np.asarray(sleepers_x_m, dtype=float)
    return np.min(np.abs(np.asarray(x_m)[:, None] - sleepers[None, :]), axis=1)


def _fill_lost(strain: np.ndarray) -> np.ndarray:
    """Linear interpolation over NaN along time, per column (ends held); every column needs a finite sample."""
    lost = np.isnan(strain)
    if not lost.any():
        return strain
    n = strain.shape[0]
    index = np.arange(n)[:, None]
    # Index of the last finite sample at or before each row, and of the next one at or after.
    before = np.maximum.accumulate(np.where(lost, -1, index), axis=0)
    after = np.minimum.accumulate(np.where(lost, n, index)[::-1], axis=0)[::-1]
    first_ok = np.argmax(~lost, axis=0)
    last_ok = n - 1 - np.argmax(~lost[::-1], axis=0)
    before = np.where(before < 0, first_ok[None, :], before)
    after = np.where(after >= n, last_ok[None, :], after)
    cols = np.arange(strain.shape[1])[None, :]
    y0, y1 = strain[before, cols], strain[after, cols]
    span = np.maximum(after - before, 1)
    filled = y0 + (y1 - y0) * (index - before) / span
    return np.where(lost, filled, strain)


def _segments(values: np.ndarray, columns: np.ndarray, centres: np.ndarray, before: int, length: int
              ) -> tuple[np.ndarray, np.ndarray]:
    """Per j, ``values[centres[j] - before : centres[j] - before + length, columns[j]]``, mirrored past the ends.

    Indexes the window directly (no copy of its whole columns: at 10 km/h a window is ~7x
    longer than the segments).  Returns the (length, n_g) segments and the (n_g,) window
    index of their first row.
    """
    n = values.shape[0]
    start = centres - before
    rows = start[None, :] + np.arange(length)[:, None]
    if start.min() >= 0 and start.max() + length <= n:
        return values[rows, columns[None, :]], start
    # Even reflection keeps the quasi-static curve smooth where a segment leaves the window.
    period = 2 * n
    rows_mod = np.mod(rows, period)
    rows_in = np.where(rows_mod < n, rows_mod, period - 1 - rows_mod)
    return values[rows_in, columns[None, :]], start


def _line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Least-squares slope and intercept of y against x (closed form; >= 2 distinct x)."""
    dx = x - x.mean()
    slope = float(np.dot(dx, y - y.mean()) / np.dot(dx, dx))
    return slope, float(y.mean() - slope * x.mean())


def _peak_offsets(smooth: np.ndarray, centre_row: int, half_width: int) -> np.ndarray:
    """Row offset (samples, parabola-refined) of each column's maximum near ``centre_row``; NaN if at the edge."""
    lo, hi = centre_row - half_width, centre_row + half_width + 1
    part = smooth[lo:hi]
    i = np.argmax(part, axis=0)
    inner = (i > 0) & (i < part.shape[0] - 1)
    cols = np.arange(part.shape[1])
    i_c = np.clip(i, 1, part.shape[0] - 2)
    y0, y1, y2 = part[i_c - 1, cols], part[i_c, cols], part[i_c + 1, cols]
    curvature = y0 - 2.0 * y1 + y2
    with np.errstate(divide="ignore", invalid="ignore"):
        shift = np.where(curvature < 0, 0.5 * (y0 - y2) / curvature, 0.0)
    return np.where(inner, lo + i + shift - centre_row, np.nan)


def prepare_wheel(layout: Layout, window: WheelWindow, unusable: dict[str, str],
                  params: FlatParams) -> PreparedWheel:
    """Fit timing, high-pass and static load of one wheel's foot gratings.

    Parameters
    ----------
    layout : Layout
    window : WheelWindow
        The wheel's window; its ``foot`` group is used.
    unusable : dict of str to str
        Gratings known to be unusable before looking (layout ``faulty``, passage health),
        with the reason.
    params : FlatParams

    Returns
    -------
    PreparedWheel
    """
    header = window.header
    try:
        group = next(g for g in header.groups if g.group == FOOT_GROUP)
    except StopIteration:
        raise ValueError(f"window of axle {header.axle_index} {header.side} has no "
                         f"'{FOOT_GROUP}' group") from None
    strain = np.asarray(window.strain_ue[FOOT_GROUP], dtype=float)
    if strain.shape != (group.frame_count, len(group.sensor_ids)):
        raise ValueError(f"window foot strain has shape {strain.shape}, header says "
                         f"{(group.frame_count, len(group.sensor_ids))}")
    if not header.speed_kmh > 0:
        raise ValueError(f"window of axle {header.axle_index} {header.side}: speed_kmh must be "
                         f"> 0, got {header.speed_kmh}")
    if group.frame_count < 5:
        raise ValueError(f"window of axle {header.axle_index} {header.side} has only "
                         f"{group.frame_count} foot samples")
    sensors = {s.id: s for s in layout.sensors}
    direction = 1.0 if header.direction == "+x" else -1.0
    rate = group.rate_hz
    speed0 = header.speed_kmh / 3.6
    x_mid = float(np.mean([s.x_m for s in layout.sensors if s.rail == header.rail and s.mount == "foot"]))

    excluded: dict[str, str] = {}
    columns = []
    for j, sid in enumerate(group.sensor_ids):
        sensor = sensors.get(sid)
        if sensor is None:
            raise ValueError(f"window sensor {sid!r} is not in the layout of site {layout.site!r}")
        if sensor.rail != header.rail or sensor.mount != "foot":
            continue
        if sid in unusable:
            excluded[sid] = unusable[sid]
            continue
        columns.append(j)
    x_g = np.array([sensors[group.sensor_ids[j]].x_m for j in columns])
    in_window = set(group.sensor_ids)
    for s in layout.sensors:
        if s.rail == header.rail and s.mount == "foot" and s.id not in in_window:
            excluded[s.id] = unusable.get(s.id, "not in the window")

    # Segments centred on the crossings the header predicts, long enough for the own zone,
    # the crossing search and the filter's impulse response on both sides.
    passes = passes_for_wavelength(max(speed0, params.min_speed_kmh / 3.6), rate,
                                   params.cutoff_wavelength_m)
    zone = int(np.ceil((params.own_zone_m + CROSSING_SEARCH_M) * rate
                       / max(speed0, params.min_speed_kmh / 3.6)))
    pad = impulse_response_half_length(passes)
    half = zone + pad
    centres = np.rint((header.t_center_s + direction * (x_g - x_mid) / speed0 - group.t0_s) * rate).astype(int)
    # A 5-smooth segment length keeps the FFT fast (a prime length costs 5x).
    raw, start = _segments(strain, np.array(columns, dtype=int), centres, half,
                           scipy.fft.next_fast_len(2 * half + 1, real=True))
    lost = np.isnan(raw)
    judged_rows = slice(pad, pad + 2 * zone + 1)

    lost_fraction = lost[judged_rows].mean(axis=0)
    seen = ~lost[judged_rows]
    part = raw[judged_rows]
    swing = (np.max(np.where(seen, part, -np.inf), axis=0, initial=-np.inf)
             - np.min(np.where(seen, part, np.inf), axis=0, initial=np.inf))
    keep = lost_fraction <= params.max_lost_fraction
    flat_line = keep & ~((seen.sum(axis=0) > 1) & (swing > 1e-6))  # stuck or dead: no wheel seen
    for j in np.flatnonzero(~keep | flat_line):
        excluded[group.sensor_ids[columns[j]]] = (
            f"lost {lost_fraction[j]:.0%} of samples near the wheel" if not keep[j]
            else "no strain response (stuck or dead)")
    keep &= ~flat_line
    ids = tuple(group.sensor_ids[c] for c, k in zip(columns, keep) if k)
    x_g, raw, lost, start = x_g[keep], raw[:, keep], lost[:, keep], start[keep]
    if header.speed_kmh < params.min_speed_kmh:
        excluded.update({g: f"wheel speed {header.speed_kmh:.1f} km/h is below "
                            f"{params.min_speed_kmh} km/h" for g in ids})
        ids = ()
    if not ids:
        empty = np.zeros((2 * zone + 1, 0))
        return PreparedWheel((header.axle_index, header.side), header.rail, ids, x_g, direction, x_mid,
                             group.t0_s, group.frame_count, start + pad, rate, speed0, header.t_center_s,
                             empty, empty, np.nan, np.zeros(0), passes, excluded)

    filled = _fill_lost(raw)
    smooth = repeated_savgol_periodic(filled, passes, axis=0)[judged_rows]
    residual = np.where(lost, np.nan, filled)[judged_rows] - smooth
    raw, lost, start = raw[judged_rows], lost[judged_rows], start + pad

    # Crossing line t = a + b x from the peaks of the low-passed strain.
    search = int(np.ceil(CROSSING_SEARCH_M * rate / speed0))
    t_peaks = (start + zone + _peak_offsets(smooth, zone, search)) / rate + group.t0_s
    found = np.isfinite(t_peaks)
    slope = np.nan
    if found.sum() >= 3:
        slope, intercept = _line(x_g[found], t_peaks[found])
        misfit = np.abs(t_peaks - (intercept + slope * x_g))
        good = found & (misfit <= max(5.0 * np.median(misfit[found]), 2.0 / rate))
        if good.sum() >= 3:
            slope, intercept = _line(x_g[good], t_peaks[good])
    consistent = (found.sum() >= 3 and slope * direction > 0
                  and abs(abs(slope) * speed0 - 1.0) <= MAX_SPEED_MISMATCH)
    if not consistent:
        if len(ids) >= 3:  # with fewer the wheel is not judged anyway, and says so
            warnings.warn(f"axle {header.axle_index} {header.side}: no consistent crossing peaks; "
                          "using the window header's timing", stacklevel=2)
        slope, intercept = direction / speed0, header.t_center_s - direction * x_mid / speed0
    speed = 1.0 / abs(slope)
    t_cross = intercept + slope * x_g
    t_rows = group.t0_s + (start[None, :] + np.arange(raw.shape[0])[:, None]) / rate
    u = speed * (t_rows - t_cross[None, :])

    # Crossing load: raw strain within +-1 cm of the crossing, over the influence peak.
    at_crossing = (np.abs(u) <= 0.01) & ~lost
    with np.errstate(invalid="ignore"):
        crossing_strain = (np.where(at_crossing, raw, 0.0).sum(axis=0)
                           / at_crossing.sum(axis=0))  # NaN where no sample near the crossing
    crossing_loads = crossing_strain / influence_peak(sleeper_offsets(x_g, layout.sleepers_x_m), params)
    static_load = float(np.nanmedian(crossing_loads)) if np.isfinite(crossing_loads).any() else np.nan
    return PreparedWheel(
        key=(header.axle_index, header.side), rail=header.rail, grating_ids=ids, grating_x_m=x_g,
        direction=direction, x_mid_m=x_mid, t0_s=group.t0_s, window_samples=group.frame_count,
        segment_start=start, rate_hz=rate, speed_mps=float(speed),
        t_mid_s=float(intercept + slope * x_mid), u_m=u, residual_ue=residual,
        static_load_kN=static_load, crossing_loads_kN=crossing_loads, passes=passes, excluded=excluded)
