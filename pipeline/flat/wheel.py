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

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.fft

from schemas.layout import Layout
from schemas.messages import WheelWindow

from pipeline.flat.nan_median import nan_median
from pipeline.flat.params import FlatParams
from pipeline.flat.smoothing import impulse_response_half_length, passes_for_wavelength, repeated_savgol_periodic
from pipeline.flat.stacking import ELEMENTWISE_SAMPLES, cache_sized_chunks

FOOT_GROUP = "foot"
CROSSING_SEARCH_M = 0.08
"""How far (m) the fitted crossing may lie from the one the window header predicts."""
CROSSING_LOAD_M = 0.01
"""The crossing load is the mean raw strain while the wheel is within this distance (m) of the grating."""
NEIGHBOUR_STEP_M = 0.02
"""Spacing (m) of the wheel distances at which the rail's load profile is read for neighbours
(1 cm off a neighbour's peak changes the 11 % a bogie mate takes off by 0.2 %)."""
NEIGHBOUR_NEAREST_M = 1.2
"""Nearest distance (m) at which the load profile is read for a neighbour: wheels on a rail are
at least 1.8 m apart (freight bogies 1.83 m), and from the rail's hogging dip at ~1.1 m the
profile only rises towards a neighbour."""
NEIGHBOUR_COARSE_STEPS = 5
"""The load profile is first read every this many NEIGHBOUR_STEP_M steps, then every step within
as many of the coarse maximum: a neighbour's peak rises and falls steadily over ~0.7 m on each
side (an EMU bogie mate's from 0.1 to 0.95 of the wheel's load), so the 0.1 m coarse read
lands next to it (a third of the reads of the whole grid, the same peak)."""
NEIGHBOUR_MIN_FRACTION = 0.1
"""A neighbour's peak in the load profile must reach, and rise above the profile nearer the
wheel by, this fraction of the wheel's own crossing load (an empty wagon's 25 kN next to a loaded one's 120 kN is 0.19 of it;
without a neighbour the profile stays below 0.01 of it where neighbours can be)."""
RUN_COPY_MIN_ROWS = 768
"""Segments at least this long are copied out of a Fortran-ordered window column by column, shorter
ones in one take: 21 segments from each of 64 windows not in cache took 6.8 ms by column against
7.8 ms by take at 2880 rows (10 km/h), 3.7 against 4.0 at 960, 2.9 against 2.8 at 576, 1.9 against
1.5 at 240 (120 km/h)."""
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
        The wheel's load, kN: the median over gratings of the crossing strain divided by the
        influence peak, less what the neighbouring wheels on the rail add to it.
    seen_load_kN : float
        That median with the neighbours' share left in, kN: the scale of the wheel's residual
        near the crossing (the round-wheel response is per kN of it) and the load the depth
        relation was fitted to.
    crossing_loads_kN : ndarray, shape (n_g,)
        The wheel's load by each grating at its crossing (raw strain / influence peak, less
        the neighbours' share), kN.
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
    seen_load_kN: float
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


def _fill_lost(strain: np.ndarray, lost: np.ndarray | None = None) -> np.ndarray:
    """Linear interpolation over NaN along time, per column (ends held); every column needs a finite sample.

    ``lost`` is ``np.isnan(strain)`` when the caller has it already.
    """
    if lost is None:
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


def _flat_memory(values: np.ndarray) -> tuple[np.ndarray, int, int]:
    """A 2-D array's memory as 1-D (C or Fortran order; a copy only if neither) and its row and column steps.

    Element [i, j] is ``flat[i * row_step + j * column_step]``: one 1-D take of such indices
    is cheaper than 2-D fancy indexing.
    """
    if not (values.flags.c_contiguous or values.flags.f_contiguous):
        values = np.ascontiguousarray(values)
    row_step, column_step = (s // values.itemsize for s in values.strides)
    return values.ravel(order="K"), row_step, column_step


def _segments(values: np.ndarray, columns: np.ndarray, start: np.ndarray, inside: bool, rows: np.ndarray,
              out: np.ndarray) -> None:
    """Per j, ``values[start[j] : start[j] + length, columns[j]]`` into ``out[:, j]``, mirrored past the ends.

    Indexes the window directly (no copy of its whole columns: at 10 km/h a window is ~7x
    longer than the segments).

    Parameters
    ----------
    values : ndarray, shape (n_t, n_columns)
        The window.
    columns, start : ndarray of int, shape (n_g,)
        Each segment's window column and first row.
    inside : bool
        Whether every segment lies within the window's rows (the caller checks a stack at once).
    rows : ndarray of int, shape (length,)
        ``np.arange(length)``, shared by a stack's calls.
    out : ndarray, shape (length, n_g)
    """
    length = rows.size
    if inside and values.flags.f_contiguous:
        if length >= RUN_COPY_MIN_ROWS:
            # Each segment is one run of a column's memory (the segmenter's windows): long runs
            # are copied run by run, no index array.
            for j, (column, first) in enumerate(zip(columns.tolist(), start.tolist())):
                out[:, j] = values[first:first + length, column]
        else:  # segment by segment, straight into a Fortran-ordered stack's columns
            values.ravel(order="F").take(np.add.outer(columns * values.shape[0] + start, rows), out=out.T,
                                         mode="clip")  # every index is inside: clip only skips take's buffering
        return
    if inside and values.flags.c_contiguous:
        n_columns = values.shape[1]
        values.ravel().take(np.add.outer(start * n_columns + columns, rows * n_columns), out=out.T, mode="clip")
        return
    at = start[None, :] + rows[:, None]
    if not inside:
        # Even reflection keeps the quasi-static curve smooth where a segment leaves the window.
        period = 2 * values.shape[0]
        at = np.mod(at, period)
        at = np.where(at < values.shape[0], at, period - 1 - at)
    out[...] = values[at, columns[None, :]]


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


@dataclass(frozen=True)
class _RailGeometry:
    """Foot gratings of a layout, looked up once per batch of wheels."""

    sensors: dict
    x_mid_m: dict[str, float]
    foot_ids: dict[str, tuple[str, ...]]
    columns: dict = field(default_factory=dict)  # (rail, window sensor ids): see _rail_columns

    @classmethod
    def of(cls, layout: Layout) -> _RailGeometry:
        foot = {rail: [s for s in layout.sensors if s.rail == rail and s.mount == "foot"]
                for rail in {s.rail for s in layout.sensors}}
        return cls(sensors={s.id: s for s in layout.sensors},
                   x_mid_m={rail: float(np.mean([s.x_m for s in on_rail])) for rail, on_rail in foot.items() if on_rail},
                   foot_ids={rail: tuple(s.id for s in on_rail) for rail, on_rail in foot.items()})


@dataclass  # not frozen: a frozen dataclass's __init__ took 4.5 us against 0.6 for these 17 fields, per wheel
class _Plan:
    """Which window columns one wheel's segments take, where they are centred and how long they are."""

    window: WheelWindow
    strain: np.ndarray
    t0_s: float
    frame_count: int
    rate_hz: float
    direction: float
    speed0_mps: float
    x_mid_m: float
    columns: np.ndarray
    column_ids: tuple[str, ...]  # the gratings of ``columns``
    x_g: np.ndarray
    excluded: dict[str, str]
    passes: int
    zone: int
    pad: int
    length: int

    @property
    def shape_key(self) -> tuple:
        """Wheels with the same key are filtered together in one stacked pass (each its own passes)."""
        return self.rate_hz, self.length, self.zone, self.pad


def _rail_columns(geometry: _RailGeometry, layout: Layout, rail: str, sensor_ids: tuple[str, ...],
                  unusable: dict[str, str]) -> tuple[np.ndarray, tuple[str, ...], np.ndarray, dict[str, str]]:
    """Window columns of the rail's usable foot gratings, their ids and positions (m), and the gratings left out.

    Cached per batch (:attr:`_RailGeometry.columns`): every wheel of a rail has the same columns.
    """
    key = (rail, sensor_ids)
    if key not in geometry.columns:
        sensors = geometry.sensors
        excluded: dict[str, str] = {}
        columns = []
        for j, sid in enumerate(sensor_ids):
            sensor = sensors.get(sid)
            if sensor is None:
                raise ValueError(f"window sensor {sid!r} is not in the layout of site {layout.site!r}")
            if sensor.rail != rail or sensor.mount != "foot":
                continue
            if sid in unusable:
                excluded[sid] = unusable[sid]
                continue
            columns.append(j)
        in_window = set(sensor_ids)
        for sid in geometry.foot_ids.get(rail, ()):
            if sid not in in_window:
                excluded[sid] = unusable.get(sid, "not in the window")
        geometry.columns[key] = (np.array(columns, dtype=int), tuple(sensor_ids[j] for j in columns),
                                 np.array([sensors[sensor_ids[j]].x_m for j in columns]), excluded)
    columns, ids, x_g, excluded = geometry.columns[key]
    return columns, ids, x_g, dict(excluded)


def _plan(geometry: _RailGeometry, layout: Layout, window: WheelWindow, unusable: dict[str, str],
          params: FlatParams) -> _Plan:
    """Check one window and plan its segments (see :func:`prepare_wheels`)."""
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
    direction = 1.0 if header.direction == "+x" else -1.0
    rate = group.rate_hz
    speed0 = header.speed_kmh / 3.6
    x_mid = geometry.x_mid_m.get(header.rail, np.nan)

    columns, column_ids, x_g, excluded = _rail_columns(geometry, layout, header.rail, tuple(group.sensor_ids),
                                                       unusable)

    # Segments centred on the crossings the header predicts, long enough for the own zone,
    # the crossing search and the filter's impulse response on both sides.
    passes = passes_for_wavelength(max(speed0, params.min_speed_kmh / 3.6), rate,
                                   params.cutoff_wavelength_m)
    zone = math.ceil((params.own_zone_m + CROSSING_SEARCH_M) * rate / max(speed0, params.min_speed_kmh / 3.6))
    pad = impulse_response_half_length(passes)
    # A 5-smooth segment length keeps the FFT fast (a prime length costs 5x).
    length = scipy.fft.next_fast_len(2 * (zone + pad) + 1, real=True)
    return _Plan(window, strain, group.t0_s, group.frame_count, rate, direction, speed0,
                 x_mid, columns, column_ids, x_g, excluded, passes, zone, pad, length)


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
    return prepare_wheels(layout, [window], unusable, params)[0]


def prepare_wheels(layout: Layout, windows: list[WheelWindow], unusable: dict[str, str],
                   params: FlatParams) -> list[PreparedWheel]:
    """:func:`prepare_wheel` of several wheels, in one stacked pass per segment shape.

    Every step is column by column (a grating's segment never mixes with another's), so
    wheels whose segments have the same length and zone are stacked side by side, in
    cache-sized chunks (:mod:`pipeline.flat.stacking`), and filtered (each column with its
    wheel's passes), searched and fitted together (crossing lines by per-wheel sums): the
    same numbers as one wheel at a time, without the per-call cost 21 gratings at a time.

    Parameters
    ----------
    layout : Layout
    windows : list of WheelWindow, length n_w
    unusable : dict of str to str
        As for :func:`prepare_wheel`, the same for every window.
    params : FlatParams

    Returns
    -------
    list of PreparedWheel, length n_w, in the order of ``windows``.
    """
    geometry = _RailGeometry.of(layout)
    plans = [_plan(geometry, layout, window, unusable, params) for window in windows]
    by_shape: dict[tuple, list[int]] = {}
    for i, plan in enumerate(plans):
        by_shape.setdefault(plan.shape_key, []).append(i)
    prepared: list[PreparedWheel | None] = [None] * len(plans)
    for members in by_shape.values():
        for chunk in cache_sized_chunks(members, [plans[i].length * plans[i].columns.size for i in members]):
            for i, wheel in zip(chunk, _prepare_stack(layout, [plans[i] for i in chunk], params)):
                prepared[i] = wheel
    return prepared


def _unjudged(plan: _Plan, grating_x_m: np.ndarray, segment_start: np.ndarray, rows: int,
              excluded: dict[str, str]) -> PreparedWheel:
    """A wheel with no usable grating (each excluded with its reason): the detector's insufficient data."""
    header = plan.window.header
    empty = np.zeros((rows, 0))
    return PreparedWheel((header.axle_index, header.side), header.rail, (), grating_x_m, plan.direction,
                         plan.x_mid_m, plan.t0_s, plan.frame_count, segment_start, plan.rate_hz, plan.speed0_mps,
                         header.t_center_s, empty, empty, np.nan, np.nan, np.zeros(0), plan.passes, excluded)


def _prepare_stack(layout: Layout, plans: list[_Plan], params: FlatParams) -> list[PreparedWheel]:
    """Prepare wheels of one segment shape: their gratings' segments side by side, shape (length, sum n_g)."""
    rate, length, zone, pad = plans[0].shape_key
    bounds = np.cumsum([0] + [len(p.columns) for p in plans])
    raw = np.empty((length, bounds[-1]), order="F")  # each column contiguous: the FFT runs along it
    # Segments centred on the crossings the headers predict (window rows), all columns at once.
    of_plans = lambda values: np.repeat(values, np.diff(bounds))  # noqa: E731
    x_all = np.concatenate([p.x_g for p in plans])
    centres = np.rint((of_plans([p.window.header.t_center_s for p in plans])
                       + of_plans([p.direction for p in plans]) * (x_all - of_plans([p.x_mid_m for p in plans]))
                       / of_plans([p.speed0_mps for p in plans]) - of_plans([p.t0_s for p in plans]))
                      * rate).astype(int)
    start = centres - (zone + pad)
    # Wheels with every segment inside their window, checked for all columns at once.
    outside_before = np.concatenate([[0], np.cumsum((start < 0) | (start + length > of_plans([p.frame_count
                                                                                              for p in plans])))])
    inside = (outside_before[bounds[1:]] == outside_before[bounds[:-1]]).tolist()
    rows = np.arange(length)
    for p, a, b, whole in zip(plans, bounds[:-1].tolist(), bounds[1:].tolist(), inside):
        if b > a:
            _segments(p.strain, p.columns, start[a:b], whole, rows, raw[:, a:b])
    lost = np.isnan(raw)
    judged_rows = slice(pad, pad + 2 * zone + 1)

    judged_count = 2 * zone + 1
    lost_count = lost[judged_rows].sum(axis=0)
    lost_fraction = lost_count / judged_count
    part = raw[judged_rows]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns: excluded below
        swing = np.fmax.reduce(part, axis=0) - np.fmin.reduce(part, axis=0)  # over the samples seen
    keep = lost_fraction <= params.max_lost_fraction
    with np.errstate(invalid="ignore"):
        flat_line = keep & ~((judged_count - lost_count > 1) & (swing > 1e-6))  # stuck or dead: no wheel seen
    # Columns left out are filtered too (each column alone), their values never read.
    filled = _fill_lost(raw, lost)
    column_passes = np.repeat([p.passes for p in plans], np.diff(bounds))
    smooth = repeated_savgol_periodic(filled, column_passes, axis=0)[judged_rows]
    any_lost = bool(lost_count.any())
    lost, start = lost[judged_rows], start + pad
    residual = (np.where(lost, np.nan, filled[judged_rows]) if any_lost else raw[judged_rows]) - smooth

    fitted = []  # (slot, plan, stack columns, ids, excluded) of wheels with gratings
    searches = []  # their crossing-search half-widths (samples)
    wheels: list[PreparedWheel | None] = []
    usable = keep & ~flat_line
    usable_columns = np.flatnonzero(usable)  # each wheel's kept columns are a slice of these
    first_usable = np.searchsorted(usable_columns, bounds).tolist()
    usable_flags, lost_fractions = usable.tolist(), lost_fraction.tolist()
    for k, (p, a, b) in enumerate(zip(plans, bounds[:-1].tolist(), bounds[1:].tolist())):
        header = p.window.header
        excluded = dict(p.excluded)
        kept = usable_columns[first_usable[k]:first_usable[k + 1]]
        if kept.size == b - a:  # usually: every column usable, the ids are the plan's
            ids = p.column_ids
        else:
            for j in range(a, b):
                if not usable_flags[j]:
                    excluded[p.column_ids[j - a]] = (f"lost {lost_fractions[j]:.0%} of samples near the wheel"
                                                     if not keep[j] else "no strain response (stuck or dead)")
            ids = tuple(p.column_ids[j - a] for j in kept.tolist())
        if header.speed_kmh < params.min_speed_kmh:
            excluded.update({g: f"wheel speed {header.speed_kmh:.1f} km/h is below "
                                f"{params.min_speed_kmh} km/h" for g in ids})
            ids = ()
        if not ids:
            wheels.append(_unjudged(p, x_all[kept], start[kept], 2 * zone + 1, excluded))
            continue
        searches.append(int(np.ceil(CROSSING_SEARCH_M * rate / p.speed0_mps)))
        fitted.append((len(wheels), p, kept, ids, excluded))
        wheels.append(None)
    if not fitted:
        return wheels

    # Every fitted wheel's columns at once: crossing lines, u and the crossing loads.
    columns = np.concatenate([f[2] for f in fitted])
    widths = [f[2].size for f in fitted]
    per_column = lambda values: np.repeat(np.array(values, dtype=float), widths)  # noqa: E731
    x_g = x_all[columns]
    owner = np.repeat(np.arange(len(fitted)), widths)
    # Crossing line t = a + b x from the peaks of the low-passed strain; wheels of one shape
    # share one or two search half-widths.
    search = np.repeat(searches, widths)
    offsets = np.empty(columns.size)
    for half_width in set(searches):
        chosen = search == half_width
        offsets[chosen] = _peak_offsets(smooth, zone, half_width)[columns[chosen]]
    t_peaks = (start[columns] + zone + offsets) / rate + per_column([f[1].t0_s for f in fitted])
    wheel_slopes, wheel_intercepts, failures = _crossing_lines([f[1] for f in fitted], x_g, t_peaks, owner)
    if failures:
        # Without its crossings the wheel's position along the array is unknown: judging it on
        # the header's timing would compare strain against the wrong part of the round-wheel
        # response (a header off by 5 % in speed put every crossing outside the search).
        for k, reason in failures.items():
            slot, p, kept, ids, excluded = fitted[k]
            wheels[slot] = _unjudged(p, x_all[kept], start[kept], 2 * zone + 1,
                                     {**excluded, **{g: reason for g in ids}})
        judged = np.array([k not in failures for k in range(len(fitted))])
        fitted = [f for f, keep_wheel in zip(fitted, judged) if keep_wheel]
        if not fitted:
            return wheels
        wheel_slopes, wheel_intercepts = wheel_slopes[judged], wheel_intercepts[judged]
        chosen_columns = np.repeat(judged, widths)
        columns, x_g = columns[chosen_columns], x_g[chosen_columns]
        widths = [f[2].size for f in fitted]
        owner = np.repeat(np.arange(len(fitted)), widths)
    slope, intercept = wheel_slopes[owner], wheel_intercepts[owner]
    speed = 1.0 / np.abs(slope)
    t_cross = intercept + slope * x_g
    # u = speed (t0 + window row / rate - t_cross) is linear in the row: its first row plus
    # a step per row, two passes over the stack (to ~1e-15 of the direct form).
    first_row_s = start[columns] / rate + per_column([f[1].t0_s for f in fitted])
    u = np.multiply.outer(np.arange(residual.shape[0], dtype=float), speed / rate)
    u += (first_row_s - t_cross) * speed
    # Crossing load: raw strain within +-1 cm of the crossing, over the influence peak.  u
    # grows with the row, so only a band of rows around the crossings can be that near.
    crossing_row = (t_cross - first_row_s) * rate
    reach_rows = CROSSING_LOAD_M / speed * rate
    first_row = max(int(np.floor(np.min(crossing_row - reach_rows))) - 2, 0)
    band = slice(first_row, max(min(int(np.ceil(np.max(crossing_row + reach_rows))) + 3, u.shape[0]), first_row))
    at_crossing = np.abs(u[band]) <= CROSSING_LOAD_M
    if any_lost:
        at_crossing &= ~lost[band][:, columns]
    with np.errstate(invalid="ignore"):
        crossing_strain = (np.where(at_crossing, raw[judged_rows][band][:, columns], 0.0).sum(axis=0)
                           / at_crossing.sum(axis=0))  # NaN where no sample near the crossing
    peak_ue_per_kN = influence_peak(sleeper_offsets(x_g, layout.sleepers_x_m), params)
    crossing_loads = crossing_strain / peak_ue_per_kN
    if columns.size < residual.shape[1]:  # with every column kept the stack is already the wheels' residual
        residual = residual[:, columns]
    seen_loads = _group_medians(crossing_loads, owner, np.isfinite(crossing_loads), len(fitted))
    static_loads = seen_loads
    if params.neighbour_influence_ratio:
        # The rail carries the neighbours' loads too: take off what they add at each crossing.
        window_columns = np.concatenate([p.columns for p in plans])[columns]
        neighbour_kN = neighbour_loads_kN([f[1] for f in fitted], window_columns, t_cross, 1.0 / np.abs(wheel_slopes),
                                          peak_ue_per_kN, widths, seen_loads, params)
        crossing_loads = crossing_loads - neighbour_kN[owner]
        static_loads = seen_loads - neighbour_kN
    t_mids = (wheel_intercepts + wheel_slopes * np.array([f[1].x_mid_m for f in fitted])).tolist()
    done = iter(np.cumsum([0] + widths))
    lo = next(done)
    for (slot, p, kept, ids, excluded), static_load, seen_load, t_mid, hi in zip(
            fitted, static_loads.tolist(), seen_loads.tolist(), t_mids, done):
        header = p.window.header
        loads = crossing_loads[lo:hi]
        wheels[slot] = PreparedWheel(
            key=(header.axle_index, header.side), rail=header.rail, grating_ids=ids, grating_x_m=x_g[lo:hi],
            direction=p.direction, x_mid_m=p.x_mid_m, t0_s=p.t0_s, window_samples=p.frame_count,
            segment_start=start[kept], rate_hz=rate, speed_mps=float(speed[lo]),
            t_mid_s=t_mid, u_m=u[:, lo:hi], residual_ue=residual[:, lo:hi], static_load_kN=static_load,
            seen_load_kN=seen_load, crossing_loads_kN=loads, passes=p.passes, excluded=excluded)
        lo = hi
    return wheels


@dataclass(frozen=True)
class _ProfileReader:
    """Reads wheels' load profiles: per grating of the wheels, where its window's memory holds the wheel's crossing.

    Built once per batch (:func:`neighbour_loads_kN`); arrays have one entry per grating of the
    wheels, wheel after wheel, and the (n, 1) ones broadcast against the distances read.
    """

    memory: list[np.ndarray]  # each wheel's window as 1-D memory (:func:`_flat_memory`)
    widths: list[int]
    first: list[int]  # each wheel's first grating
    crossing_row: np.ndarray  # (n,): window row (fractional) of the wheel's crossing
    rows_per_m: np.ndarray  # (n, 1)
    frame_count: np.ndarray  # (n, 1), unsigned
    row_step: np.ndarray  # (n, 1)
    column_start: np.ndarray  # (n,): memory index of the grating's first row
    peak_ue_per_kN: np.ndarray  # (n,)

    @classmethod
    def of(cls, plans: list[_Plan], window_columns: np.ndarray, t_cross_s: np.ndarray, speed_mps: np.ndarray,
           peak_ue_per_kN: np.ndarray, widths: list[int]) -> _ProfileReader:
        memory = [_flat_memory(p.strain) for p in plans]
        per_column = lambda values: np.repeat(values, widths)  # noqa: E731
        rate_hz = per_column([p.rate_hz for p in plans])
        return cls(memory=[m[0] for m in memory], widths=widths, first=np.cumsum([0] + widths[:-1]).tolist(),
                   crossing_row=(t_cross_s - per_column([p.t0_s for p in plans])) * rate_hz,
                   rows_per_m=(rate_hz / per_column(speed_mps))[:, None],
                   frame_count=per_column(np.array([p.frame_count for p in plans], dtype=np.uintp))[:, None],
                   row_step=per_column([m[1] for m in memory])[:, None],
                   column_start=per_column([m[2] for m in memory]) * window_columns,
                   peak_ue_per_kN=peak_ue_per_kN)

    def profiles(self, u_m: np.ndarray) -> np.ndarray:
        """Each wheel's load profile (kN) with the wheel ``u_m`` past its gratings; -inf where unseen.

        Parameters
        ----------
        u_m : ndarray, shape (n_w, n_u) or (1, n_u)
            Distances (m) per wheel, or the same for every wheel.

        Returns
        -------
        ndarray, shape (n_w, n_u)
            The median over the wheel's gratings of raw strain over influence peak, -inf where
            fewer than 3 gratings saw the wheel that far (one grating's noise is no profile).
        """
        # Read grating by grating, each along its column (the segmenter's windows are Fortran
        # ordered, and cold in cache here); the rows read are found for a chunk of wheels at once.
        widths, first = self.widths, self.first
        n_w, n_u, widest = len(widths), u_m.shape[1], max(widths)
        loads = np.full((n_w, n_u, widest), np.nan)
        for chunk in cache_sized_chunks(list(range(n_w)), [w * n_u for w in widths], ELEMENTWISE_SAMPLES):
            lo, hi = first[chunk[0]], first[chunk[-1]] + widths[chunk[-1]]
            u_chunk = u_m if u_m.shape[0] == 1 else np.repeat(u_m[chunk[0]:chunk[-1] + 1], widths[chunk[0]:chunk[-1] + 1],
                                                              axis=0)
            at = np.rint(self.crossing_row[lo:hi, None] + u_chunk * self.rows_per_m[lo:hi]).astype(np.intp)
            inside = at.view(np.uintp) < self.frame_count[lo:hi]  # a row before the first wraps to a huge unsigned
            at *= self.row_step[lo:hi]
            at += self.column_start[lo:hi, None]
            seen = np.empty(at.shape)  # the chunk's gratings, read window by window, then one divide
            spans = [(k, first[k] - lo, first[k] - lo + widths[k]) for k in chunk]
            for k, a, b in spans:
                self.memory[k].take(at[a:b], out=seen[a:b], mode="clip")  # rows outside the window: masked below
            seen /= self.peak_ue_per_kN[lo:hi, None]
            if all(widths[k] == widest for k in chunk):  # usually: the chunk's wheels fill loads in one copy
                shape = (len(chunk), widest, n_u)
                np.copyto(loads[chunk[0]:chunk[-1] + 1], seen.reshape(shape).transpose(0, 2, 1),
                          where=inside.reshape(shape).transpose(0, 2, 1))
            else:
                for k, a, b in spans:
                    np.copyto(loads[k, :, :widths[k]], seen[a:b].T, where=inside[a:b].T)
        middle, count = nan_median(loads, 2)  # over the gratings seen
        return np.where(count >= 3, middle, -np.inf)


def neighbour_loads_kN(plans: list[_Plan], window_columns: np.ndarray, t_cross_s: np.ndarray, speed_mps: np.ndarray,
                       peak_ue_per_kN: np.ndarray, widths: list[int], own_kN: np.ndarray, params: FlatParams
                       ) -> np.ndarray:
    """Load (kN) the other wheels on the rail add to each wheel's crossing loads.

    A wheel's load profile f(u) is the median over its gratings of their raw strain, over
    their influence peak, when the wheel is u (m) past them: f(0) is the crossing load, a
    neighbour d away peaks at f(+-d) = P_d + ratio(d) f(0), P_d its load, and adds
    ratio(d) P_d to f(0) (``params.neighbour_influence_ratio``).  Wheels on a rail are at
    least 1.8 m apart and the ratio is read to 3 m at most, so each side holds one
    neighbour at most: the profile's largest value on that side, when it is not at either
    end of the distances read, reaches NEIGHBOUR_MIN_FRACTION of f(0) and rises that much
    above the profile nearer the wheel.

    The peak is a kink (the rail's moment under a point load), so its height is read on the
    NEIGHBOUR_STEP_M grid, but only near the neighbour: the profile is read every
    NEIGHBOUR_COARSE_STEPS grid steps, then on the grid within that many steps of the coarse
    maximum.  One peak per side, the fine maximum lies there: the same height and distance.

    Parameters
    ----------
    plans : list of _Plan, length n_w
        The wheels' windows.
    window_columns, t_cross_s, peak_ue_per_kN : ndarray, shape (sum of widths,)
        Per grating of the wheels, wheel after wheel: its column in the wheel's window, the
        wheel's crossing time (s), its influence peak (:func:`influence_peak`).
    speed_mps : ndarray, shape (n_w,)
    widths : list of int, length n_w
        Gratings per wheel.
    own_kN : ndarray, shape (n_w,)
        Each wheel's crossing load f(0), the median over its gratings (kN; NaN: unknown).
    params : FlatParams

    Returns
    -------
    ndarray, shape (n_w,)
        Sum of ratio(d) x neighbour load over each wheel's neighbours found, kN (0 with none).
    """
    table = np.array(params.neighbour_influence_ratio, dtype=float)
    side_m = np.arange(round(max(table[0, 0], NEIGHBOUR_NEAREST_M) / NEIGHBOUR_STEP_M),
                       round(table[-1, 0] / NEIGHBOUR_STEP_M) + 1) * NEIGHBOUR_STEP_M
    n_side, n_w = side_m.size, len(plans)
    side_sign = np.array([-1.0, 1.0])[:, None]  # the wheel's two sides, each nearest first
    reader = _ProfileReader.of(plans, window_columns, t_cross_s, speed_mps, peak_ue_per_kN, widths)
    # Grid indices read: every NEIGHBOUR_COARSE_STEPS-th and the last (a flank cut by the end
    # of the distances read must stay at the end), then the steps around each coarse maximum.
    coarse = np.unique(np.append(np.arange(0, n_side, NEIGHBOUR_COARSE_STEPS), n_side - 1))
    coarse_profile = reader.profiles((side_sign * side_m[coarse]).reshape(1, -1)).reshape(n_w, 2, coarse.size)
    around = coarse[np.argmax(coarse_profile, axis=2)][..., None] + np.arange(-NEIGHBOUR_COARSE_STEPS,
                                                                             NEIGHBOUR_COARSE_STEPS + 1)
    around = np.clip(around, 0, n_side - 1)
    near_profile = reader.profiles((side_sign * side_m[around]).reshape(n_w, -1)).reshape(around.shape)
    index = np.concatenate([np.broadcast_to(coarse, coarse_profile.shape), around], axis=2)
    profile = np.concatenate([coarse_profile, near_profile], axis=2)
    best = np.argmax(near_profile, axis=2)[..., None]
    at = np.take_along_axis(around, best, axis=2)[..., 0]
    height = np.take_along_axis(near_profile, best, axis=2)[..., 0]
    nearer_low = np.min(np.where(index <= np.maximum(at - 1, 0)[..., None], profile, np.inf), axis=2)
    beside = [np.take_along_axis(near_profile, np.clip(best + step, 0, around.shape[2] - 1), axis=2)[..., 0]
              for step in (-1, 1)]
    threshold = NEIGHBOUR_MIN_FRACTION * own_kN[:, None]
    with np.errstate(invalid="ignore"):
        # Not at an end of the distances read, nor next to an unseen one: there the window's
        # edge (or the nearest distance read) cuts a flank, which is no neighbour's peak.
        found = ((at > 0) & (at < n_side - 1) & np.isfinite(beside[0]) & np.isfinite(beside[1])
                 & (height >= threshold) & (height - nearer_low >= threshold))
    ratio = np.interp(side_m[at], table[:, 0], table[:, 1])
    # The wheel adds ratio(d) of its own load to its neighbour's peak in turn.
    return np.where(found, ratio * (height - ratio * own_kN[:, None]), 0.0).sum(axis=1)


def _group_medians(values: np.ndarray, group: np.ndarray, use: np.ndarray, n_groups: int) -> np.ndarray:
    """Median of ``values[use]`` per group, NaN for a group with none; shape (n_groups,).

    ``group`` (ints in [0, n_groups)) is the group of each value; one sort for all groups.
    """
    chosen, members = values[use], group[use]
    if not chosen.size:  # take() cannot clip into an empty array
        return np.full(n_groups, np.nan)
    order = np.lexsort((chosen, members))
    ordered = chosen[order]
    count = np.bincount(members, minlength=n_groups)
    first = np.cumsum(count) - count
    low, high = first + np.maximum(count - 1, 0) // 2, first + count // 2
    with np.errstate(invalid="ignore"):
        return np.where(count > 0, (ordered.take(low, mode="clip") + ordered.take(high, mode="clip")) / 2.0,
                        np.nan)


def _lines(x: np.ndarray, t: np.ndarray, group: np.ndarray, use: np.ndarray, n_groups: int
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares slope and intercept of t against x over ``use``, per group; and how many were used.

    Closed form with centred sums; NaN slope for a group with fewer than 2 distinct x.
    """
    used = np.bincount(group, weights=use, minlength=n_groups)
    with np.errstate(invalid="ignore", divide="ignore"):
        x_mean = np.bincount(group, weights=np.where(use, x, 0.0), minlength=n_groups) / used
        t_mean = np.bincount(group, weights=np.where(use, t, 0.0), minlength=n_groups) / used
        dx = np.where(use, x - x_mean[group], 0.0)
        slope = (np.bincount(group, weights=np.where(use, dx * (t - t_mean[group]), 0.0), minlength=n_groups)
                 / np.bincount(group, weights=dx * dx, minlength=n_groups))
    return slope, t_mean - slope * x_mean, used


def _crossing_lines(plans: list[_Plan], x_g: np.ndarray, t_peaks: np.ndarray, wheel: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, dict[int, str]]:
    """Slope (s/m) and intercept (s) of each wheel's crossing line t = a + b x fitted to its peak times.

    ``x_g``, ``t_peaks`` and ``wheel`` (index into ``plans``) have one entry per grating of
    the wheels.  Peaks farther from the line than 5 median misfits (at least 2 samples) are
    dropped and the line refitted.  A wheel whose peaks are not its crossings (fewer than 3
    found, wrong direction, speed off the header's by more than MAX_SPEED_MISMATCH) has no
    line: it is returned in the third value, index into ``plans`` to the reason, its slope
    and intercept NaN; one with fewer than 3 gratings (never judged) gets the header's timing.
    """
    n = len(plans)
    found = np.isfinite(t_peaks)
    slope, intercept, n_found = _lines(x_g, t_peaks, wheel, found, n)
    with np.errstate(invalid="ignore"):
        misfit = np.abs(t_peaks - (intercept[wheel] + slope[wheel] * x_g))
        allowed = np.maximum(5.0 * _group_medians(misfit, wheel, found, n),
                             2.0 / np.array([p.rate_hz for p in plans]))
        good = found & (misfit <= allowed[wheel])
    refit_slope, refit_intercept, n_good = _lines(x_g, t_peaks, wheel, good, n)
    refit = (n_good >= 3) & (n_good < n_found)  # with every peak good the refit would repeat the fit
    slope, intercept = np.where(refit, refit_slope, slope), np.where(refit, refit_intercept, intercept)
    speed0 = np.array([p.speed0_mps for p in plans])
    direction = np.array([p.direction for p in plans])
    with np.errstate(invalid="ignore"):
        fitted_speed = 1.0 / np.abs(slope)
        consistent = ((n_found >= 3) & (slope * direction > 0)
                      & (np.abs(fitted_speed / speed0 - 1.0) <= MAX_SPEED_MISMATCH))
    failures = {}
    columns_of = np.bincount(wheel, minlength=n)
    for i in np.flatnonzero(~consistent).tolist():
        plan = plans[i]
        header = plan.window.header
        if columns_of[i] < 3:
            # Not judged anyway (too few gratings, and the verdict says so): the header's
            # timing fills in the numbers.
            slope[i] = plan.direction / plan.speed0_mps
            intercept[i] = header.t_center_s - plan.direction * plan.x_mid_m / plan.speed0_mps
        elif n_found[i] < 3:
            failures[i] = (f"crossing peak found on {int(n_found[i])} gratings, need 3: the window header's "
                           f"timing (t_center {header.t_center_s:.3f} s, {header.speed_kmh:.1f} km/h) "
                           f"does not put this wheel within {CROSSING_SEARCH_M} m of them")
        else:
            failures[i] = (f"crossing peaks give {3.6 * direction[i] * np.sign(slope[i]) * fitted_speed[i]:.1f} "
                           f"km/h along travel, the window header {header.speed_kmh:.1f} km/h: not this "
                           "wheel's crossings")
    failed = list(failures)
    slope[failed], intercept[failed] = np.nan, np.nan
    return slope, intercept, failures
