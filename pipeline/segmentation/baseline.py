"""Unloaded reading of every grating, which drifts with temperature.

Two estimates with different jobs:

* :class:`IdleBaseline` follows the quiet track block by block for the trigger.  It is
  fed with a lag of ``pre_trigger_s`` so the rail bending ahead of an approaching wheel
  never leaks into it before the trigger fires.
* :class:`BlockHistory` keeps per-block statistics; :meth:`BlockHistory.reference` fits
  a line (offset + drift) to the quiet blocks before a passage start and is the
  ``lambda_ref(t)`` of the passage's strain, for every group alike.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np


def block_stats(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-column statistics of one block, without warnings for all-NaN columns.

    Parameters
    ----------
    values : np.ndarray
        Wavelengths, nm, shape (n, m).

    Returns
    -------
    mean, maximum, ptp : np.ndarray
        nm, shape (m,); NaN (``-inf`` for ``maximum``) where a column is all NaN.
    lost : np.ndarray
        NaN count per column, int, shape (m,).
    """
    lost_mask = np.isnan(values)
    lost = lost_mask.sum(axis=0)
    valid = values.shape[0] - lost
    mean = np.where(valid > 0, np.where(lost_mask, 0.0, values).sum(axis=0) / np.maximum(valid, 1),
                    np.nan)
    maximum = np.where(lost_mask, -np.inf, values).max(axis=0)
    minimum = np.where(lost_mask, np.inf, values).min(axis=0)
    ptp = np.where(valid > 0, maximum - minimum, np.nan)
    return mean, maximum, ptp, lost


class IdleBaseline:
    """Exponential average of quiet block means, fed ``lag_blocks`` late.

    Parameters
    ----------
    n_sensors : int
    alpha : float
        Weight of one block, ``block_s / tau_s``.
    lag_blocks : int
        Blocks held back before they enter the average.
    """

    def __init__(self, n_sensors: int, alpha: float, lag_blocks: int):
        self.alpha = alpha
        self.level = np.full(n_sensors, np.nan)
        self._queue: deque[np.ndarray] = deque()
        self.lag_blocks = lag_blocks

    def push(self, block_mean: np.ndarray) -> None:
        """Add the mean of one quiet block (nm, shape (m,))."""
        if np.isnan(self.level).all():
            self.level = block_mean.copy()
            return
        self._queue.append(block_mean)
        if len(self._queue) > self.lag_blocks:
            mean = self._queue.popleft()
            update = self.level + self.alpha * (mean - self.level)
            self.level = np.where(np.isnan(mean), self.level, np.where(np.isnan(self.level), mean, update))

    def drop_recent(self) -> None:
        """Forget the held-back blocks (they saw the train that has just triggered)."""
        self._queue.clear()

    def relearn(self, block_mean: np.ndarray) -> None:
        """Restart from the current reading (after a capped passage)."""
        self._queue.clear()
        self.level = block_mean.copy()


@dataclass(frozen=True)
class ReferenceLine:
    """``lambda_ref(t) = level + slope * (t - t_ref)`` per grating (nm, nm/s, s); shape (m,)."""

    level_nm: np.ndarray
    slope_nm_per_s: np.ndarray
    t_ref_s: float

    def at(self, t_s: np.ndarray) -> np.ndarray:
        """Reference at times ``t_s`` (shape (n,)), nm, shape (n, m)."""
        return self.level_nm + np.multiply.outer(t_s - self.t_ref_s, self.slope_nm_per_s)


class BlockHistory:
    """Ring of per-block statistics of one group.

    Parameters
    ----------
    n_sensors : int
    capacity : int
        Blocks kept.
    block_len : int
        Samples per block.
    """

    def __init__(self, n_sensors: int, capacity: int, block_len: int):
        self.capacity = capacity
        self.block_len = block_len
        self.t_mid = np.full(capacity, np.nan)
        self.mean = np.full((capacity, n_sensors), np.nan)
        self.ptp = np.full((capacity, n_sensors), np.nan)
        self.lost = np.zeros((capacity, n_sensors), dtype=np.int64)
        self._count = 0

    def push(self, t_mid_s: float, mean: np.ndarray, ptp: np.ndarray, lost: np.ndarray) -> None:
        slot = self._count % self.capacity
        self.t_mid[slot] = t_mid_s
        self.mean[slot] = mean
        self.ptp[slot] = ptp
        self.lost[slot] = lost
        self._count += 1

    def clear(self) -> None:
        self.t_mid[:] = np.nan
        self._count = 0

    def _select(self, lo_s: float, hi_s: float, exclude: list[tuple[float, float]]) -> np.ndarray:
        mask = (self.t_mid >= lo_s) & (self.t_mid < hi_s)
        for a, b in exclude:
            mask &= ~((self.t_mid >= a) & (self.t_mid <= b))
        return np.flatnonzero(mask)

    def reference(self, t_start_s: float, fit_s: float,
                  exclude: list[tuple[float, float]]) -> ReferenceLine:
        """Line fitted per grating to quiet block means in ``[t_start - fit_s, t_start)``.

        Blocks inside ``exclude`` intervals (earlier passages) are left out.  A grating with
        fewer than two quiet blocks gets a flat line at its mean (NaN if it has none).
        """
        rows = self._select(t_start_s - fit_s, t_start_s, exclude)
        t = self.t_mid[rows][:, None]
        y = self.mean[rows]
        w = ~np.isnan(y)
        n = w.sum(axis=0)
        y0 = np.where(w, y, 0.0)
        n_safe = np.maximum(n, 1)
        t_bar = (w * t).sum(axis=0) / n_safe
        y_bar = y0.sum(axis=0) / n_safe
        dt = np.where(w, t - t_bar, 0.0)
        sxx = (dt * dt).sum(axis=0)
        sxy = (dt * (y0 - y_bar)).sum(axis=0)
        slope = np.where((n >= 2) & (sxx > 0), sxy / np.where(sxx > 0, sxx, 1.0), 0.0)
        level = np.where(n > 0, y_bar + slope * (t_start_s - t_bar), np.nan)
        return ReferenceLine(level, slope, t_start_s)

    def lost_fraction(self, lo_s: float, hi_s: float) -> np.ndarray:
        """Share of samples lost per grating over blocks in ``[lo_s, hi_s)``; NaN if none."""
        rows = self._select(lo_s, hi_s, [])
        if rows.size == 0:
            return np.full(self.mean.shape[1], np.nan)
        return self.lost[rows].sum(axis=0) / (rows.size * self.block_len)

    def max_ptp(self, lo_s: float, hi_s: float) -> np.ndarray:
        """Largest in-block wavelength range per grating over ``[lo_s, hi_s)``, nm; NaN if none."""
        rows = self._select(lo_s, hi_s, [])
        ptp = self.ptp[rows]
        if rows.size == 0:
            return np.full(self.mean.shape[1], np.nan)
        finite = ~np.isnan(ptp)
        return np.where(finite.any(axis=0), np.where(finite, ptp, -np.inf).max(axis=0), np.nan)
