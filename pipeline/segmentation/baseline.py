"""Unloaded reading of every grating, which drifts with temperature.

Both estimates come from per-block statistics kept in a :class:`BlockHistory`:

* :meth:`BlockHistory.idle_reference` is the trigger's baseline on quiet track: the mean
  of the blocks ``[lag + avg, lag)`` before an epoch start, fixed for the epoch.  The lag
  (the pre-trigger margin) keeps the rail bending ahead of an approaching wheel out of it.
* :meth:`BlockHistory.reference` fits a line (offset + drift) to the quiet blocks before
  a passage start: the ``lambda_ref(t)`` of that passage's strain, for every group alike.
* :func:`refit_reference` refits that line inside a long passage from blocks during which
  no axle was near a grating: temperature keeps drifting (up to ~0.5 ue/s), so a line
  extrapolated over a minute-long slow passage ends up past the pulse threshold.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.segmentation.stream import ring_slots


@dataclass(frozen=True)
class BlockStats:
    """Per-block, per-column statistics of a run of blocks; arrays of shape (K, m).

    ``maximum``/``minimum``/``mean`` are NaN where a block's column is all NaN;
    ``lost`` counts NaN samples.
    """

    mean: np.ndarray
    maximum: np.ndarray
    minimum: np.ndarray
    lost: np.ndarray


def block_stats(values: np.ndarray, block_len: int) -> BlockStats:
    """Statistics of every block of a run.

    Parameters
    ----------
    values : np.ndarray
        Wavelengths, nm, shape (K * block_len, m).
    block_len : int
    """
    n_blocks, m = values.shape[0] // block_len, values.shape[1]
    # copied with the position in the block first: every reduction then runs over long
    # contiguous rows of K * m cells instead of short rows per block
    blocks = np.empty((block_len, n_blocks, m))
    blocks[...] = values.reshape(n_blocks, block_len, m).transpose(1, 0, 2)
    maximum = np.fmax.reduce(blocks, axis=0)
    mean = blocks.sum(axis=0).ravel()
    mean /= block_len
    # a cell with a NaN has a NaN sum; one whose every sample is lost (a dead grating) has
    # a NaN maximum too and keeps its NaN mean: only the partly lost ones are looked into
    empty = np.isnan(maximum).ravel()
    lost = np.where(empty, block_len, 0)
    holed = np.flatnonzero(np.isnan(mean) & ~empty)
    if holed.size:
        cells = blocks.reshape(block_len, -1).T[holed]  # (h, block_len)
        lost_mask = np.isnan(cells)
        lost[holed] = lost_mask.sum(axis=1)
        mean[holed] = np.where(lost_mask, 0.0, cells).sum(axis=1) / (block_len - lost[holed])
    return BlockStats(mean.reshape(n_blocks, m), maximum, np.fmin.reduce(blocks, axis=0), lost.reshape(n_blocks, m))


@dataclass(frozen=True)
class ReferenceLine:
    """``lambda_ref(i) = level + slope * (i - index_ref)`` per grating, on the sample index.

    Indexing by sample rather than by time stamp keeps the strain independent of which
    batch set the clock (a replay starts its clock at another batch than the live run).

    Attributes
    ----------
    level_nm : np.ndarray
        Shape (m,); NaN for a grating with no quiet data.
    slope_nm_per_sample : np.ndarray
        Shape (m,).
    index_ref : np.ndarray
        Shape (m,), sample index at which ``level_nm`` holds.
    """

    level_nm: np.ndarray
    slope_nm_per_sample: np.ndarray
    index_ref: np.ndarray

    def at(self, index: np.ndarray, columns: np.ndarray | slice = slice(None)) -> np.ndarray:
        """Reference at sample indices (shape (n,)) for ``columns``, nm, shape (n, c)."""
        return self.level_nm[columns] + (np.subtract.outer(index, self.index_ref[columns])
                                         * self.slope_nm_per_sample[columns])


def refit_reference(reference: ReferenceLine, index_mid: np.ndarray, mean_nm: np.ndarray,
                    quiet: np.ndarray, min_span_samples: float) -> ReferenceLine:
    """Refit the reference of every column that has quiet blocks.

    Parameters
    ----------
    reference : ReferenceLine
        The current line; columns without a quiet block keep it.
    index_mid : np.ndarray
        Mid sample index of each block, ascending, shape (r,), r >= 1.
    mean_nm : np.ndarray
        Block means, nm, shape (r, m) (NaN: block all lost).
    quiet : np.ndarray
        bool, shape (r, m): the block is unloaded for that column.
    min_span_samples : float
        Quiet blocks spanning less than this fix only the level (with the current
        slope): the slope of a short stretch is mostly noise.

    Returns
    -------
    ReferenceLine
    """
    w = quiet & ~np.isnan(mean_nm)
    n = w.sum(axis=0)
    n_safe = np.maximum(n, 1)
    i = index_mid[:, None]
    y = np.where(w, mean_nm, 0.0)
    i_bar = (w * i).sum(axis=0) / n_safe
    y_bar = y.sum(axis=0) / n_safe
    di = np.where(w, i - i_bar, 0.0)
    sxx = (di * di).sum(axis=0)
    # blocks in sample order: a column's span runs from its first to its last block used
    span = index_mid[len(w) - 1 - np.argmax(w[::-1], axis=0)] - index_mid[np.argmax(w, axis=0)]
    own_slope = (n >= 2) & (sxx > 0) & (span >= min_span_samples)
    slope = np.where(own_slope, (di * (y - y_bar)).sum(axis=0) / np.where(sxx > 0, sxx, 1.0),
                     reference.slope_nm_per_sample)
    found = n > 0
    return ReferenceLine(np.where(found, y_bar, reference.level_nm),
                         np.where(found, slope, reference.slope_nm_per_sample),
                         np.where(found, i_bar, reference.index_ref))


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
        self.index_mid = np.zeros(capacity)
        self.mean = np.full((capacity, n_sensors), np.nan)
        self.ptp = np.full((capacity, n_sensors), np.nan)
        self.lost = np.zeros((capacity, n_sensors), dtype=np.int64)
        self._count = 0

    def push(self, t_mid_s: np.ndarray, index_mid: np.ndarray, stats: BlockStats) -> None:
        """Append a run of blocks (mid times and sample indices, shape (K,), K <= capacity)."""
        slots = ring_slots(self._count, t_mid_s.size, self.capacity)
        self.t_mid[slots] = t_mid_s
        self.index_mid[slots] = index_mid
        self.mean[slots] = stats.mean
        self.ptp[slots] = stats.maximum - stats.minimum
        self.lost[slots] = stats.lost
        self._count += t_mid_s.size

    @property
    def pushed(self) -> int:
        """Blocks pushed so far (the newest is in slot ``(pushed - 1) % capacity``)."""
        return self._count

    def clear(self) -> None:
        self.t_mid[:] = np.nan
        self._count = 0

    def rows_in(self, lo_s: float, hi_s: float, exclude: list[tuple[float, float]]) -> np.ndarray:
        """Slots of the blocks with mid time in ``[lo_s, hi_s)`` outside ``exclude``, oldest first.

        In sample order, not slot order: where the ring has wrapped depends on when the stream
        began, and sums over the blocks must not (a replay starts the ring elsewhere).
        """
        rows = np.flatnonzero(self.in_interval(lo_s, hi_s, exclude))
        return rows[np.argsort(self.index_mid[rows], kind="stable")]

    def in_interval(self, lo_s: float, hi_s: float, exclude: list[tuple[float, float]]) -> np.ndarray:
        """bool, shape (capacity,): does the slot hold a block with mid time in
        ``[lo_s, hi_s)`` outside ``exclude``?"""
        mask = (self.t_mid >= lo_s) & (self.t_mid < hi_s)
        for a, b in exclude:
            mask &= ~((self.t_mid >= a) & (self.t_mid <= b))
        return mask

    def reference(self, t_start_s: float, fit_s: float,
                  exclude: list[tuple[float, float]]) -> ReferenceLine:
        """Line fitted per grating to quiet block means in ``[t_start - fit_s, t_start)``.

        Blocks inside ``exclude`` intervals (earlier passages) are left out; the fit is
        against the blocks' sample index.  A grating with fewer than two quiet blocks
        gets a flat line at its mean (NaN if it has none).
        """
        rows = self.rows_in(t_start_s - fit_s, t_start_s, exclude)
        i = self.index_mid[rows][:, None]
        y = self.mean[rows]
        w = ~np.isnan(y)
        n = w.sum(axis=0)
        y0 = np.where(w, y, 0.0)
        n_safe = np.maximum(n, 1)
        i_bar = (w * i).sum(axis=0) / n_safe
        y_bar = y0.sum(axis=0) / n_safe
        di = np.where(w, i - i_bar, 0.0)
        sxx = (di * di).sum(axis=0)
        sxy = (di * (y0 - y_bar)).sum(axis=0)
        slope = np.where((n >= 2) & (sxx > 0), sxy / np.where(sxx > 0, sxx, 1.0), 0.0)
        return ReferenceLine(np.where(n > 0, y_bar, np.nan), slope, i_bar)

    def idle_reference(self, t_s: float, lag_s: float, avg_s: float,
                       exclude: list[tuple[float, float]]) -> np.ndarray | None:
        """Mean block reading per grating over ``[t_s - lag_s - avg_s, t_s - lag_s)``, nm.

        Blocks inside ``exclude`` intervals are left out; None when no block is left.
        """
        rows = self.rows_in(t_s - lag_s - avg_s, t_s - lag_s, exclude)
        if rows.size == 0:
            return None
        y = self.mean[rows]
        n = (~np.isnan(y)).sum(axis=0)
        return np.where(n > 0, np.where(np.isnan(y), 0.0, y).sum(axis=0) / np.maximum(n, 1), np.nan)

    def lost_fraction(self, lo_s: float, hi_s: float) -> np.ndarray:
        """Share of samples lost per grating over blocks in ``[lo_s, hi_s)``; NaN if none."""
        rows = self.rows_in(lo_s, hi_s, [])
        if rows.size == 0:
            return np.full(self.mean.shape[1], np.nan)
        return self.lost[rows].sum(axis=0) / (rows.size * self.block_len)

    def max_ptp(self, lo_s: float, hi_s: float) -> np.ndarray:
        """Largest in-block wavelength range per grating over ``[lo_s, hi_s)``, nm; NaN if none."""
        rows = self.rows_in(lo_s, hi_s, [])
        ptp = self.ptp[rows]
        if rows.size == 0:
            return np.full(self.mean.shape[1], np.nan)
        finite = ~np.isnan(ptp)
        return np.where(finite.any(axis=0), np.where(finite, ptp, -np.inf).max(axis=0), np.nan)
