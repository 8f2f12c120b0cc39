"""Column-wise robust statistics of arrays with NaN (faster than numpy's nan-functions on
the small wheel x order arrays of one train)."""

from __future__ import annotations

import numpy as np


def robust_columns(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Median, spread (1.4826 MAD) and count of the finite values of each column.

    Parameters
    ----------
    values : ndarray, shape (n_rows, n_columns)
        NaN where not measured; all-NaN columns give NaN median and spread.
    """
    count = np.isfinite(values).sum(axis=0)
    median = nanmedian_columns(values, count)
    spread = 1.4826 * nanmedian_columns(np.abs(values - median), count)
    return median, spread, count.astype(float)


def nanmedian_columns(values: np.ndarray, count: np.ndarray) -> np.ndarray:
    # np.sort puts NaN last, so the finite values of a column are its first ``count`` rows.
    ordered = np.sort(values, axis=0)
    lower = np.clip((count - 1) // 2, 0, None)
    upper = np.clip(count // 2, 0, None)
    if values.shape[0] == 0:
        return np.full(values.shape[1], np.nan)
    columns = np.arange(values.shape[1])
    median = 0.5 * (ordered[lower, columns] + ordered[upper, columns])
    return np.where(count > 0, median, np.nan)
