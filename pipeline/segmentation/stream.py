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


def all_set(mask: np.ndarray) -> bool:
    """``mask.all()`` for a bool array, by counting: a ufunc reduction costs a few
    microseconds per call, several times ``count_nonzero``'s, and these run per window."""
    return np.count_nonzero(mask) == mask.size


def ring_slots(first: int, n: int, capacity: int) -> slice | np.ndarray:
    """Slots of ring positions ``first .. first + n - 1`` in a ring of ``capacity``: a
    slice (one piece, a view when indexing) unless they wrap around its end."""
    a = first % capacity
    return slice(a, a + n) if a + n <= capacity else np.arange(first, first + n) % capacity


@dataclass(frozen=True)
class Run:
    """Consecutive internal blocks of one group, ready to be processed.

    Attributes
    ----------
    start_index : int
        Absolute sample index of the first row (a multiple of the block length).
    values : np.ndarray
        Wavelengths, nm, shape (n_blocks * block_len, n_sensors); NaN where lost or
        never received.  May be a view into the ring buffer: valid until the next write.
    missing_rows : int
        Rows never received (NaN in every column).
    """

    start_index: int
    values: np.ndarray
    missing_rows: int = 0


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
        # valid only where _filled; written once here so no page faults hit the stream
        self._ring = np.full((self.ring_len, n_sensors), np.nan)
        self._filled = np.zeros(self.ring_len, dtype=bool)
        self._anchors: list[tuple[int, float]] = []  # (sample index, time) where the clock was set
        # a recorded clock to start from (replay), used when the first batch agrees with it
        self.seed_anchor: tuple[int, float] | None = None
        self.first_time_s = -np.inf  # time of the stream's first sample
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

    def times_of(self, index: np.ndarray) -> np.ndarray:
        """Vectorised :meth:`time_of` for an array of sample indices, s."""
        index = np.asarray(index)
        if len(self._anchors) == 1:
            a_index, a_t = self._anchors[0]
            return a_t + (index - a_index) / self.rate_hz
        a_index = np.array([a[0] for a in self._anchors])
        a_t = np.array([a[1] for a in self._anchors])
        k = np.clip(np.searchsorted(a_index, index, side="right") - 1, 0, None)
        return a_t[k] + (index - a_index[k]) / self.rate_hz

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
    def linear_clock(self) -> bool:
        """Is time a linear function of sample index (no clock jump kept)?"""
        return len(self._anchors) <= 1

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
        slot = first % self.ring_len
        if first == self.received_end >= self.next_block and slot + n <= self.ring_len:
            # the usual batch: right after the last one, in one piece of the ring
            self._check_clock(first, t0_s)
            self._ring[slot:slot + n] = values
            self._filled[slot:slot + n] = True
            self.received_end = end
            return None
        if end <= self.next_block:
            if t0_s > self.time_of(self.received_end) + self.clock_tol_s:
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
        # the ring as at most two contiguous pieces
        s0 = lo % self.ring_len
        pieces = [(s0, min(self.ring_len, s0 + end - lo))]
        if s0 + end - lo > self.ring_len:
            pieces.append((0, s0 + end - lo - self.ring_len))
        fresh_total = 0
        offset = lo - first
        for a, b in pieces:
            fresh = ~self._filled[a:b]
            n_fresh = int(fresh.sum())
            fresh_total += n_fresh
            if n_fresh == b - a:
                self._ring[a:b] = values[offset:offset + b - a]
            elif n_fresh:
                self._ring[a:b][fresh] = values[offset:offset + b - a][fresh]
            self._filled[a:b] = True
            offset += b - a
        if fresh_total == 0:
            c[f"{self.name}.duplicate_batches"] += 1
        elif fresh_total < end - lo:
            c[f"{self.name}.duplicate_samples"] += end - lo - fresh_total
        return None

    def reset(self) -> None:
        """Forget the stream: the next batch starts a new clock and ring."""
        self._filled[:] = False
        self._anchors.clear()
        self.next_block = None
        self.received_end = None

    def anchor_at(self, index: float) -> tuple[int, float]:
        """The (sample index, time s) the clock counts from at ``index``."""
        return next(((int(i), t) for i, t in reversed(self._anchors) if i <= index),
                    (int(self._anchors[0][0]), self._anchors[0][1]))

    def _start(self, first: int, t0_s: float) -> None:
        self.first_time_s = float(t0_s)
        self._anchors = [(first, float(t0_s))]
        seed, self.seed_anchor = self.seed_anchor, None
        if seed is not None and abs(seed[1] + (first - seed[0]) / self.rate_hz - t0_s) <= self.clock_tol_s:
            self._anchors = [(int(seed[0]), float(seed[1]))]  # the recorded live clock
        self.next_block = first - first % self.block_len
        self.received_end = first  # the block's samples before ``first`` stay empty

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
            self._filled[:] = False
            return
        self._filled[np.arange(lo, hi) % self.ring_len] = False

    # -- output ----------------------------------------------------------------------------
    def next_ready_run(self, final: bool = False) -> Run | None:
        """All consecutive blocks that are complete or given up for late data.

        A block with a hole waits until data ``reorder_len`` past its end has arrived (or
        ``final``); the hole is then NaN.  With ``final`` a last partial block is padded.
        """
        if self.next_block is None:
            return None
        bl = self.block_len
        n_blocks = (self.received_end - self.next_block) // bl
        if final and self.next_block + n_blocks * bl < self.received_end:
            n_blocks += 1
        if n_blocks == 0:
            return None
        start = self.next_block
        slots = ring_slots(start, n_blocks * bl, self.ring_len)
        filled = self._filled[slots]
        n_ready = n_blocks if all_set(filled) else self._ready_blocks(start, filled.reshape(n_blocks, bl), final)
        if n_ready == 0:
            return None
        n = n_ready * bl
        received = min(n, self.received_end - start)
        filled = filled[:n]
        # a view where the ring is in one piece: used before the ring moves on
        values = self._ring[slots][:n] if isinstance(slots, slice) else self._ring.take(slots[:n], axis=0)
        if received == n and all_set(filled):
            missing = 0
        else:
            if isinstance(slots, slice):
                values = values.copy()  # the holes are marked in a copy, not in the ring
            values[~filled] = np.nan
            values[received:] = np.nan  # padding of a final partial block
            lost = int((~filled[:received]).sum())
            self.counters[f"{self.name}.lost_samples"] += lost
            missing = lost + n - received
        self.next_block = start + n
        return Run(start, values, missing)

    def _ready_blocks(self, start: int, filled: np.ndarray, final: bool) -> int:
        """How many leading blocks (``filled``: bool, shape (K, block_len)) are complete or
        given up for late data."""
        stops = start + self.block_len * np.arange(1, filled.shape[0] + 1)
        complete = filled.all(axis=1) | final | (self.received_end >= stops + self.reorder_len)
        waiting = np.flatnonzero(~complete)
        return int(waiting[0]) if waiting.size else filled.shape[0]

    def read_samples(self, index: np.ndarray, column: np.ndarray) -> np.ndarray:
        """Single samples (NaN where outside the ring's received data), shape of ``index``."""
        kept = (index >= self.received_end - self.ring_len) & (index < self.received_end)
        slots = index % self.ring_len
        return np.where(kept & self._filled[slots], self._ring[slots, column], np.nan)

    def read(self, lo: int, hi: int, columns: np.ndarray | None = None) -> np.ndarray:
        """Samples [lo, hi) of ``columns`` (all by default), NaN where not held.

        Returns
        -------
        np.ndarray
            Shape (hi - lo, len(columns)).
        """
        keep_lo = max(lo, self.received_end - self.ring_len)
        keep_hi = max(keep_lo, min(hi, self.received_end))
        cols = slice(None) if columns is None else columns
        a, b = keep_lo % self.ring_len, keep_lo % self.ring_len + keep_hi - keep_lo
        if b <= self.ring_len:  # one contiguous piece of the ring
            rows, filled = self._ring[a:b, cols], self._filled[a:b]
            if columns is None:
                rows = rows.copy()
        else:
            slots = np.arange(keep_lo, keep_hi) % self.ring_len
            rows, filled = self._ring.take(slots, axis=0)[:, cols], self._filled[slots]
        if not all_set(filled):
            rows[~filled] = np.nan
        if keep_lo == lo and keep_hi == hi:
            return rows
        out = np.full((hi - lo, rows.shape[1]), np.nan)
        out[keep_lo - lo:keep_lo - lo + len(rows)] = rows
        return out
