"""Wheel pulses on every foot grating: a Schmitt trigger per grating.

A wheel rolling over a foot grating raises its strain into a bump (sagging moment under
the load).  A pulse starts at the first sample above ``on`` and ends at the first later
sample below ``off``, so the short dips of a flat impact inside the bump never split it;
NaN samples keep the state.  Its time is the centroid of ``max(strain - off, 0)``: the
influence line is symmetric about the load, so the centroid is when the wheel is over the
grating, and a narrow impact spike barely moves it.

The finder counts samples on whatever grid it is given (the segmenter gives it every
5th foot sample, 1 kHz).  For speed the trigger runs per (block, grating) cell: block
minimum and maximum decide most cells at once (all below ``off``, all above ``on``, all
in between), and only the cells that may hold a transition are looked at sample by
sample.  The result is exactly the sample-by-sample trigger, whatever the run length.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# bounds from block extremes are widened by this much so rounding never misjudges a cell
_BOUND_SLACK_UE = 1e-6


@dataclass(frozen=True)
class PulseSpan:
    """Completed pulses, in order of their end sample (then column); arrays of shape (p,).

    ``start``/``end`` are absolute sample indices, the pulse being ``[start, end)``.
    """

    column: np.ndarray
    start: np.ndarray
    end: np.ndarray


class PulseFinder:
    """Schmitt trigger over all columns of a group, carried from run to run.

    Parameters
    ----------
    n_columns : int
    on_ue, off_ue : float
        Hysteresis thresholds, microstrain.
    min_samples : int
        Shorter pulses (read-out spikes) are dropped.
    """

    def __init__(self, n_columns: int, on_ue: float, off_ue: float, min_samples: int):
        self.on_ue = on_ue
        self.off_ue = off_ue
        self.min_samples = min_samples
        self.active = np.zeros(n_columns, dtype=bool)
        self.open_start = np.zeros(n_columns, dtype=np.int64)
        # what rewind needs of the last run: its start, block length, state after every
        # block, open starts before it and its transitions sorted by column, then time
        self._last_run: tuple | None = None

    def reset(self) -> None:
        self.active[:] = False
        self._last_run = None

    def rewind(self, n_blocks: int) -> None:
        """Set the trigger state to what it was after the first ``n_blocks`` blocks of the
        last :meth:`run` (what running those blocks alone would have left)."""
        start_index, block_len, state_after, open_start, index, column, rising = self._last_run
        self.active = state_after[n_blocks - 1].copy()
        # a column's open pulse starts at its latest rise so far (transitions sorted by
        # column, then time), else where it had opened before that run
        rose = rising & (index < start_index + n_blocks * block_len)
        rise_column, rise_index = column[rose], index[rose]
        latest = np.flatnonzero(np.append(rise_column[1:] != rise_column[:-1], True)) if rise_column.size else []
        self.open_start = open_start.copy()
        self.open_start[rise_column[latest]] = rise_index[latest]

    def run(self, start_index: int, block_len: int, strain_lo: np.ndarray, strain_hi: np.ndarray,
            lost: np.ndarray, enabled: np.ndarray, cell_strain) -> PulseSpan:
        """Advance the trigger over K blocks.

        Parameters
        ----------
        start_index : int
            Absolute index of the run's first sample.
        block_len : int
        strain_lo, strain_hi : np.ndarray
            Lower and upper bounds of each cell's strain, microstrain, shape (K, m)
            (NaN for an all-NaN cell).
        lost : np.ndarray
            NaN samples per cell, shape (K, m).
        enabled : np.ndarray
            bool, shape (m,); disabled columns never start a pulse.
        cell_strain : callable
            ``cell_strain(blocks, columns)`` -> strain of those cells, shape (c, block_len).

        Returns
        -------
        PulseSpan
        """
        on, off = self.on_ue, self.off_ue
        n_blocks, m = strain_hi.shape
        # a cell whose every read sample is below off (above on) ends low (high), NaN or not
        # (the bounds of an all-NaN cell are NaN: neither); an all-NaN cell, one between
        # the thresholds and a disabled column carry the state; the rest are looked at
        low = (strain_hi < off - _BOUND_SLACK_UE) & enabled
        high = (strain_lo > on + _BOUND_SLACK_UE) & enabled
        between = (strain_lo > off + _BOUND_SLACK_UE) & (strain_hi < on - _BOUND_SLACK_UE)
        ub, uc = np.nonzero(enabled & ~(low | high | between | (lost == block_len)))

        # states are set as 2 * position + state (-1: left unchanged), so that a running
        # maximum gives the latest setting so far and its lowest bit the state it set
        two_k = 2 * np.arange(n_blocks)[:, None]
        latest = np.where(low, two_k, np.where(high, two_k + 1, -1))  # per cell
        if ub.size:
            s = cell_strain(ub, uc)
            rows = np.arange(block_len)
            in_cell = np.where(s > on, 2 * rows + 1, np.where(s < off, 2 * rows, -1))
            np.maximum.accumulate(in_cell, axis=1, out=in_cell)
            latest[ub, uc] = np.where(in_cell[:, -1] >= 0, two_k[ub, 0] + (in_cell[:, -1] & 1), -1)
        np.maximum.accumulate(latest, axis=0, out=latest)
        state_after = np.where(latest >= 0, (latest & 1) == 1, self.active)  # after every cell
        start_state = np.vstack([self.active[None, :], state_after[:-1]])

        # transitions: (absolute sample, column, rising?)
        t_index, t_col, t_rise = [], [], []
        block_start = start_index + block_len * np.arange(n_blocks)
        # decided cells that change the state (fall in a low cell, rise in a high one)
        b, c = np.nonzero((low | high) & (high != start_state))
        first = np.zeros(b.size, dtype=np.int64)  # the transition is at the first read sample
        holed = np.flatnonzero(lost[b, c] > 0)
        if holed.size:
            first[holed] = np.argmax(~np.isnan(cell_strain(b[holed], c[holed])), axis=1)
        t_index.append(block_start[b] + first)
        t_col.append(c)
        t_rise.append(high[b, c])
        if ub.size:
            s0 = start_state[ub, uc]
            st = np.where(in_cell >= 0, (in_cell & 1) == 1, s0[:, None])
            prev = np.hstack([s0[:, None], st[:, :-1]])
            i, r = np.nonzero(st != prev)
            t_index.append(block_start[ub[i]] + r)
            t_col.append(uc[i])
            t_rise.append(st[i, r])
        index = np.concatenate(t_index)
        column = np.concatenate(t_col)
        rising = np.concatenate(t_rise)
        order = np.lexsort((index, column))
        index, column, rising = index[order], column[order], rising[order]
        self._last_run = (start_index, block_len, state_after, self.open_start.copy(), index, column, rising)
        spans = self._pair(index, column, rising)
        self.active = state_after[-1].copy()
        return spans

    def _pair(self, index: np.ndarray, column: np.ndarray, rising: np.ndarray) -> PulseSpan:
        """Match each fall with the rise before it (transitions sorted by column, time).

        A fall's pulse starts at the latest rise of its column before it, or where the
        column's pulse opened in an earlier run; the last rise of a column opens its next.
        """
        position = np.arange(index.size)
        latest_rise = np.maximum.accumulate(np.where(rising, position, -1))
        column_first = np.searchsorted(column, column, side="left")  # column-sorted
        own_rise = latest_rise >= column_first
        start = np.where(own_rise, index[np.maximum(latest_rise, 0)], self.open_start[column])
        is_last = np.ones(index.size, dtype=bool)
        is_last[:-1] = column[1:] != column[:-1]
        last_of_column = np.flatnonzero(is_last)
        opened = last_of_column[own_rise[last_of_column]]
        self.open_start[column[opened]] = index[latest_rise[opened]]
        pulse = ~rising & (index - start >= self.min_samples)
        order = np.lexsort((column[pulse], index[pulse]))
        return PulseSpan(column[pulse][order], start[pulse][order], index[pulse][order])


def pulse_centroids(span: PulseSpan, strain_of_samples, off_ue: float, step: int = 1) -> np.ndarray:
    """Centroid index of every pulse, from every ``step``-th sample.

    Parameters
    ----------
    span : PulseSpan
        Pulses in absolute sample indices (starts on the ``step`` grid).
    strain_of_samples : callable
        ``strain_of_samples(index, column)`` -> strain, microstrain, of those samples
        (1-D arrays of equal length).
    off_ue : float
    step : int
        Sample spacing of the grid the centroid is taken on.

    Returns
    -------
    np.ndarray
        Fractional absolute sample index, shape (p,).
    """
    lengths = (span.end - span.start + step - 1) // step
    seg = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    offset = (np.arange(lengths.sum()) - np.repeat(seg, lengths)) * step
    strain = strain_of_samples(np.repeat(span.start, lengths) + offset, np.repeat(span.column, lengths))
    weight = np.where(strain > off_ue, strain - off_ue, 0.0)
    w = np.add.reduceat(weight, seg)
    wi = np.add.reduceat(weight * offset, seg)
    return span.start + np.where(w > 0, wi / np.where(w > 0, w, 1.0), 0.5 * (span.end - span.start))
