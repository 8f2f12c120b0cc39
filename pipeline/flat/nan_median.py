"""Median ignoring NaN along one axis, by one sort (numpy's nanmedian is ~10x slower on the
detector's short axes: a rail's wheels, a wheel's gratings)."""

from __future__ import annotations

import numpy as np


def nan_median(values: np.ndarray, axis: int, finite: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Median of ``values`` along ``axis`` ignoring NaN, and how many values it is of.

    Parameters
    ----------
    values : ndarray
    axis : int
    finite : ndarray of bool, optional
        ``np.isfinite(values)``, when the caller has it already.

    Returns
    -------
    median : ndarray
        ``values``' shape without ``axis``; NaN where every value is NaN.
    count : ndarray of int
        The finite values each median is of, same shape.
    """
    ordered = np.sort(values, axis=axis)  # NaN sort last
    count = (np.isfinite(values) if finite is None else finite).sum(axis=axis, keepdims=True)
    # The middle one or two of the finite values; with none, the first (NaN) twice.
    low = np.take_along_axis(ordered, np.maximum(count - 1, 0) // 2, axis=axis)
    high = np.take_along_axis(ordered, count // 2, axis=axis)
    return np.squeeze((low + high) / 2.0, axis=axis), np.squeeze(count, axis=axis)
