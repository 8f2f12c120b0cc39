"""One wheel's foot strain prepared for judging: timing, high-pass residual, static load.

The wheel's position is fitted from the data: with the wheel right over a grating the
quasi-static foot strain peaks, so the peak times of the low-passed strain against the
gratings' positions give the crossing line t(x) (speed and timing) more precisely than
the segmentation's axle time.  Every sample then gets the signed distance u (m, along
travel) of the wheel past each grating; the round-wheel response is a function of u only.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from schemas.layout import Layout
from schemas.messages import WheelWindow

from pipeline.flat.params import FlatParams
from pipeline.flat.smoothing import passes_for_wavelength, repeated_savgol

FOOT_GROUP = "foot"


@dataclass(frozen=True)
class PreparedWheel:
    """Foot-strain quantities of one wheel, on the window's own time axis.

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
    t_s : ndarray, shape (n_t,)
        Sample times, s.
    rate_hz : float
    speed_mps : float
        Fitted speed over the array, m/s.
    t_mid_s : float
        Fitted time the wheel passes the middle of the array, s.
    u_m : ndarray, shape (n_t, n_g)
        Signed distance of the wheel past each grating (m, positive after the crossing).
    residual_ue : ndarray, shape (n_t, n_g)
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
    t_s: np.ndarray
    rate_hz: float
    speed_mps: float
    t_mid_s: float
    u_m: np.ndarray
    residual_ue: np.ndarray
    static_load_kN: float
    crossing_loads_kN: np.ndarray
    passes: int
    excluded: dict[str, str]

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
    """Linear interpolation over NaN along time, per column (ends held)."""
    filled = strain.copy()
    index = np.arange(strain.shape[0])
    for j in range(strain.shape[1]):
        lost = np.isnan(strain[:, j])
        if lost.any():
            filled[lost, j] = np.interp(index[lost], index[~lost], strain[~lost, j])
    return filled


def _responds(values: np.ndarray) -> bool:
    """True when a grating's samples near the wheel move at all."""
    return values.size > 1 and float(np.ptp(values)) > 1e-6


def _peak_time(t: np.ndarray, y: np.ndarray, centre: float, half_width: float) -> float:
    """Time of the maximum of ``y`` within ``centre +- half_width``, parabola-refined; NaN if none."""
    inside = np.flatnonzero(np.abs(t - centre) <= half_width)
    if inside.size < 3:
        return np.nan
    i = inside[np.argmax(y[inside])]
    if i in (inside[0], inside[-1]):
        return np.nan  # the maximum is at the edge of the search: no clear crossing peak
    y0, y1, y2 = y[i - 1], y[i], y[i + 1]
    curvature = y0 - 2.0 * y1 + y2
    shift = 0.5 * (y0 - y2) / curvature if curvature < 0 else 0.0
    return float(t[i] + shift * (t[1] - t[0]))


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
    sensors = {s.id: s for s in layout.sensors}
    direction = 1.0 if header.direction == "+x" else -1.0
    rate = group.rate_hz
    t = group.t0_s + np.arange(group.frame_count) / rate
    speed0 = header.speed_kmh / 3.6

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
    x_all = np.array([sensors[group.sensor_ids[j]].x_m for j in columns])
    x_mid = float(np.mean([s.x_m for s in layout.sensors if s.rail == header.rail and s.mount == "foot"]))
    raw = strain[:, columns]

    # Predicted crossings from the header; only needed to know where to look.
    t_cross0 = header.t_center_s + direction * (x_all - x_mid) / speed0
    near = np.abs(t[:, None] - t_cross0[None, :]) <= params.own_zone_m / speed0
    lost = np.isnan(raw)
    lost_fraction = (lost & near).sum(axis=0) / np.maximum(near.sum(axis=0), 1)
    keep = lost_fraction <= params.max_lost_fraction
    # A stuck or dead grating shows no wheel at all.
    flat_line = np.array([keep[j] and not _responds(raw[near[:, j] & ~lost[:, j], j])
                          for j in range(raw.shape[1])], dtype=bool)
    for j in np.flatnonzero(~keep | flat_line):
        sid = group.sensor_ids[columns[j]]
        excluded[sid] = ("lost {:.0%} of samples near the wheel".format(lost_fraction[j])
                         if not keep[j] else "no strain response (stuck or dead)")
    keep &= ~flat_line
    columns = [c for c, k in zip(columns, keep) if k]
    x_g = x_all[keep]
    raw = raw[:, keep]
    lost = lost[:, keep]
    t_cross0 = t_cross0[keep]
    ids = tuple(group.sensor_ids[j] for j in columns)

    passes = passes_for_wavelength(speed0, rate, params.cutoff_wavelength_m)
    if raw.shape[1] == 0:
        return PreparedWheel((header.axle_index, header.side), header.rail, ids, x_g, direction, x_mid,
                             t, rate, speed0,
                             header.t_center_s, np.zeros((t.size, 0)), np.zeros((t.size, 0)),
                             np.nan, np.zeros(0), passes, excluded)
    filled = _fill_lost(raw)
    smooth = repeated_savgol(filled, passes, axis=0)
    residual = np.where(lost, np.nan, filled - smooth)

    # Crossing line t = a + b x from the peaks of the low-passed strain.
    search = 0.3 / speed0
    t_peaks = np.array([_peak_time(t, smooth[:, j], t_cross0[j], search) for j in range(len(ids))])
    found = np.isfinite(t_peaks)
    if found.sum() >= 3:
        slope, intercept = np.polyfit(x_g[found], t_peaks[found], 1)
        misfit = np.abs(t_peaks - (intercept + slope * x_g))
        good = found & (misfit <= max(5.0 * np.median(misfit[found]), 2.0 / rate))
        if good.sum() >= 3:
            slope, intercept = np.polyfit(x_g[good], t_peaks[good], 1)
    else:
        warnings.warn(f"axle {header.axle_index} {header.side}: fewer than 3 crossing peaks; "
                      "using the window header's timing", stacklevel=2)
        slope, intercept = direction / speed0, header.t_center_s - direction * x_mid / speed0
    speed = 1.0 / abs(slope)
    t_cross = intercept + slope * x_g
    u = speed * (t[:, None] - t_cross[None, :])

    # Crossing load: raw strain within +-1 cm of the crossing, over the influence peak.
    at_crossing = np.abs(u) <= 0.01
    crossing_strain = np.array([np.nanmean(raw[at_crossing[:, j], j]) if at_crossing[:, j].any()
                                else np.nan for j in range(len(ids))])
    crossing_loads = crossing_strain / influence_peak(sleeper_offsets(x_g, layout.sleepers_x_m), params)
    static_load = float(np.nanmedian(crossing_loads)) if np.isfinite(crossing_loads).any() else np.nan
    return PreparedWheel(
        key=(header.axle_index, header.side), rail=header.rail, grating_ids=ids, grating_x_m=x_g,
        direction=direction, x_mid_m=x_mid, t_s=t, rate_hz=rate,
        speed_mps=float(speed), t_mid_s=float(intercept + slope * x_mid), u_m=u, residual_ue=residual,
        static_load_kN=static_load, crossing_loads_kN=crossing_loads, passes=passes, excluded=excluded)
