"""Re-blocking of one sampling group's batches on absolute sample index.

Batches arrive with any size, possibly duplicated, late, with holes or with a jumping
clock.  :class:`GroupStream` writes them into a ring buffer at their absolute sample index
and hands out fixed internal blocks ``[k * block_len, (k + 1) * block_len)`` in order, so
everything downstream sees the same blocks whatever the batch boundaries were.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Block:
    """One internal block of one group.

    Attributes
    ----------
    start_index : int
        Absolute sample index of the first row (a multiple of the block length).
    t0_s : float
        Time of ``start_index`` on the sample clock, s.
    values : np.ndarray
        Wavelengths, nm, shape (block_len, n_sensors); NaN where lost or never received.
    """

    start_index: int
    t0_s: float
    values: np.ndarray


class GroupStream:
    """Ring buffer and sample clock of one sampling group.

    Parameters
    ----------
    rate_hz : float
        Nominal sample rate of the group.
    n_sensors : int
        Columns of every batch.
    block_len : int
        Samples per internal block.
    ring_len : int
        Samples kept (rounded up to whole blocks).
    reorder_len : int
        Samples past a block's end after which a hole in it is given up as lost.
    clock_tol_s : float
        Largest tolerated difference between a batch time stamp and the sample clock.
    restart_len : int
        A forward jump of more samples than this is a stream restart.
    counters : collections.Counter
        Shared counters, incremented in place (names prefixed by the group).
    """

    def __init__(self, name: str, rate_hz: float, n_sensors: int, block_len: int, ring_len: int,
                 reorder_len: int, clock_tol_s: float, restart_len: int, counters: Counter):
        self.name = name
        self.rate_hz = float(rate_hz)
        self.n_sensors = n_sensors
        self.block_len = block_len
        self.ring_len = -(-ring_len // block_len) * block_len
        self.reorder_len = reorder_len
        self.clock_tol_s = clock_tol_s
        self.restart_len = restart_len
        self.counters = counters
        self._ring = np.full((self.ring_len, n_sensors), np.nan)
        self._filled = np.zeros(self.ring_len, dtype=bool)
        self._anchors: list[tuple[int, float]] = []  # (sample index, time) where the clock was set
        self.next_block: int | None = None  # start index of the next block to process
        self.received_end: int | None = None  # one past the newest sample received

    # -- clock -----------------------------------------------------------------------------
    def time_of(self, index: float) -> float:
        """Time of a (possibly fractional) sample index on the group's sample clock, s."""
        anchor_index, anchor_t = self._anchors[-1]
        for a_index, a_t in reversed(self._anchors):
            if a_index <= index:
                anchor_index, anchor_t = a_index, a_t
                break
        return anchor_t + (index - anchor_index) / self.rate_hz

    def index_of(self, t_s: float) -> float:
        """Fractional sample index at time ``t_s`` (inverse of :meth:`time_of`)."""
        anchor_index, anchor_t = self._anchors[0]
        for a_index, a_t in self._anchors:
            if a_t <= t_s:
                anchor_index, anchor_t = a_index, a_t
        return anchor_index + (t_s - anchor_t) * self.rate_hz

    @property
    def started(self) -> bool:
        return self.next_block is not None

    @property
    def covered_until_s(self) -> float:
        """Time of the first sample not yet processed; -inf before any data."""
        return -np.inf if self.next_block is None else self.time_of(self.next_block)

    # -- input -----------------------------------------------------------------------------
    def write(self, first: int, t0_s: float, values: np.ndarray) -> str | None:
        """Store one batch (at most ``ring_len`` rows).

        Returns
        -------
        str or None
            ``"restart"`` when the batch starts a new stream (the caller must close what is
            open and call :meth:`reset` first), else None.
        """
        n = values.shape[0]
        c = self.counters
        if self.next_block is None:
            self._start(first, t0_s)
        end = first + n
        if end <= self.next_block:
            older_than_ring = end <= self.received_end - self.ring_len
            if older_than_ring and t0_s > self.time_of(self.received_end) + self.clock_tol_s:
                return "restart"  # index reset by the interrogator while time goes on
            c[f"{self.name}.late_batches"] += 1
            return None
        if first - self.received_end > self.restart_len:
            return "restart"
        if first >= self.received_end:
            self._check_clock(first, t0_s)
            if first > self.received_end:
                c[f"{self.name}.gaps"] += 1
                c[f"{self.name}.gap_samples"] += first - self.received_end
            self._clear(self.received_end, end)
            self.received_end = end
        elif end > self.received_end:
            c[f"{self.name}.overlapping_batches"] += 1
            self._clear(self.received_end, end)
            self.received_end = end
        lo = max(first, self.next_block)
        rows = np.arange(lo, end)
        slots = rows % self.ring_len
        fresh = ~self._filled[slots]
        if not fresh.any():
            c[f"{self.name}.duplicate_batches"] += 1
            return None
        if not fresh.all():
            c[f"{self.name}.duplicate_samples"] += int((~fresh).sum())
        self._ring[slots[fresh]] = values[rows[fresh] - first]
        self._filled[slots[fresh]] = True
        return None

    def reset(self) -> None:
        """Forget the stream: the next batch starts a new clock and ring."""
        self._ring[:] = np.nan
        self._filled[:] = False
        self._anchors.clear()
        self.next_block = None
        self.received_end = None

    def _start(self, first: int, t0_s: float) -> None:
        self._anchors = [(first, float(t0_s))]
        self.next_block = first - first % self.block_len
        self.received_end = self.next_block
        self._clear(self.next_block, first)

    def _check_clock(self, first: int, t0_s: float) -> None:
        if abs(t0_s - self.time_of(first)) > self.clock_tol_s:
            self.counters[f"{self.name}.clock_jumps"] += 1
            self._anchors.append((first, float(t0_s)))
            oldest = self.received_end - self.ring_len
            while len(self._anchors) > 1 and self._anchors[1][0] <= oldest:
                self._anchors.pop(0)

    def _clear(self, lo: int, hi: int) -> None:
        """Mark samples [lo, hi) empty (they wrap onto data older than the ring)."""
        if hi - lo >= self.ring_len:
            self._ring[:] = np.nan
            self._filled[:] = False
            return
        slots = np.arange(lo, hi) % self.ring_len
        self._ring[slots] = np.nan
        self._filled[slots] = False

    # -- output ----------------------------------------------------------------------------
    def next_ready_block(self, final: bool = False) -> Block | None:
        """The next block, when complete or given up for late data (always when ``final``)."""
        if self.next_block is None:
            return None
        start, stop = self.next_block, self.next_block + self.block_len
        if stop > self.received_end and not (final and start < self.received_end):
            return None
        slots = np.arange(start, stop) % self.ring_len
        complete = self._filled[slots].all()
        if not complete and not final and self.received_end < stop + self.reorder_len:
            return None
        if not complete:
            self.counters[f"{self.name}.lost_samples"] += int((~self._filled[slots]).sum())
        self.next_block = stop
        return Block(start, self.time_of(start), self._ring[slots].copy())

    def read(self, lo: int, hi: int) -> np.ndarray:
        """Processed samples [lo, hi) (NaN where older than the ring), shape (hi - lo, n)."""
        out = np.full((hi - lo, self.n_sensors), np.nan)
        keep_lo = max(lo, self.received_end - self.ring_len)
        if keep_lo < hi:
            slots = np.arange(keep_lo, hi) % self.ring_len
            out[keep_lo - lo:] = self._ring[slots]
        return out
