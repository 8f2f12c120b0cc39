"""Per-wheel windows: the strain of every grating of the wheel's rail while it crosses.

A window runs from when the wheel is ``margin_m`` before the first grating of its rail (in
travel direction) to ``margin_m`` after the last one, at the axle's fitted speed.  With the
default 1.25 m (half the EMU wheelbase) every grating holds its whole influence-line bump
(zero crossings at +-0.56 m, hogging valleys at +-1.15 m) around this wheel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from pipeline.segmentation.baseline import ReferenceLine


@dataclass(frozen=True)
class GroupPart:
    """What one sampling group contributes to a window.

    Attributes
    ----------
    first_index : int
        Absolute index of the first sample.
    t0_s : float
        Time of ``first_index``, s.
    sensor_ids : list of str
        Gratings of the wheel's rail in use, in column order.
    strain_ue : np.ndarray
        Shape (frames, len(sensor_ids)).
    """

    first_index: int
    t0_s: float
    sensor_ids: list[str]
    strain_ue: np.ndarray


@dataclass
class WindowPlan:
    """A wheel window waiting for the data of every group.

    ``t_lo_s``/``t_hi_s`` bound the window; ``foot_range`` holds the same bounds as
    inclusive sample indices of the foot group and ``foot_reference`` the passage's foot
    reference when the axle was found (it is refitted along a long passage), ``refits`` how
    many refits the other groups' references take from the passage; ``parts`` fills in group by group as each
    group's stream has processed past the window's end.
    """

    passage_key: int
    axle_index: int
    side: str
    rail: str
    t_center_s: float
    speed_kmh: float
    t_lo_s: float
    t_hi_s: float
    foot_range: tuple[int, int]
    foot_reference: ReferenceLine
    refits: int
    parts: dict[str, GroupPart] = field(default_factory=dict)
    forced: bool = False  # a part was cut before its group had processed the window


def window_span(t_mid_s: float, speed_mps: float, half_span_m: float, margin_m: float,
                max_window_s: float) -> tuple[float, float, bool]:
    """Start and end time of a wheel window (on the clock of ``t_mid_s``), s, and whether
    it was clipped to ``max_window_s``.

    The window is symmetric about ``t_mid_s`` because the array is: the wheel is
    ``half_span_m + margin_m`` from the middle at both ends.
    """
    half = (half_span_m + margin_m) / max(abs(speed_mps), 1e-9)
    clipped = 2 * half > max_window_s
    if clipped:
        half = 0.5 * max_window_s
    return t_mid_s - half, t_mid_s + half, clipped


def sample_range(t_lo_s: float, t_hi_s: float, index_of) -> tuple[int, int]:
    """Inclusive sample indices inside ``[t_lo_s, t_hi_s]`` on a group's clock."""
    lo = math.ceil(index_of(t_lo_s) - 1e-9)
    hi = math.floor(index_of(t_hi_s) + 1e-9)
    return lo, max(hi, lo)


@dataclass(frozen=True)
class ColumnConversion:
    """The per-column constants of ``(lambda - lambda_ref) * 1000 / k`` for some columns of
    a group against one reference line, gathered once for all of a passage's windows.

    Attributes
    ----------
    reference : ReferenceLine
        The line they were taken from (all m columns).
    index_ref, slope_nm_per_sample, level_nm : np.ndarray
        Shape (c, 1): the line's constants of the columns, one per row.
    ue_per_nm : np.ndarray
        Shape (c,): ``1000 / k``.
    """

    reference: ReferenceLine
    index_ref: np.ndarray
    slope_nm_per_sample: np.ndarray
    level_nm: np.ndarray
    ue_per_nm: np.ndarray


def column_conversion(reference: ReferenceLine, columns: np.ndarray, k_pm_per_ue: np.ndarray) -> ColumnConversion:
    """The constants converting ``columns`` (int, shape (c,)) of a group with gauge factors
    ``k_pm_per_ue`` (shape (m,)) against ``reference``."""
    return ColumnConversion(reference, reference.index_ref[columns][:, None],
                            reference.slope_nm_per_sample[columns][:, None], reference.level_nm[columns][:, None],
                            1000.0 / k_pm_per_ue[columns])


def strain_of(wavelengths_nm: np.ndarray, first_index: int, conversion: ColumnConversion) -> np.ndarray:
    """Microstrain ``(lambda - lambda_ref) * 1000 / k`` of consecutive samples of some columns.

    Parameters
    ----------
    wavelengths_nm : np.ndarray
        Shape (n, c): the readings of samples ``first_index ..`` of the conversion's
        columns; turned into the strain in place.
    first_index : int
        Sample index of the first row.
    conversion : ColumnConversion

    Returns
    -------
    np.ndarray
        ``wavelengths_nm``, shape (n, c).
    """
    # lambda_ref = level + slope * (index - index_ref), built one column per row so each
    # per-column constant is broadcast along a long row (a row of the window is short)
    index = np.arange(first_index, first_index + len(wavelengths_nm), dtype=np.float64)
    reference_nm = index[None, :] - conversion.index_ref
    reference_nm *= conversion.slope_nm_per_sample
    reference_nm += conversion.level_nm
    np.subtract(wavelengths_nm, reference_nm.T, out=wavelengths_nm)
    wavelengths_nm *= conversion.ue_per_nm
    return wavelengths_nm
