"""One sampling group of the layout: its static facts, sample stream and block history."""

from __future__ import annotations

import math
import sys
from collections import Counter

import numpy as np

from pipeline.segmentation.baseline import BlockHistory, BlockStats, block_stats
from pipeline.segmentation.health import grating_status
from pipeline.segmentation.params import SegmentationParams
from pipeline.segmentation.stream import GroupStream
from schemas.layout import Layout

GROUP_COUNTERS = ("batches", "samples", "late_batches", "duplicate_batches", "duplicate_samples",
                  "overlapping_batches", "gaps", "gap_samples", "lost_samples", "clock_jumps",
                  "restarts", "nan_samples")


class SamplingGroup:
    """Static facts and live state of one sampling group.

    Parameters
    ----------
    layout : schemas.layout.Layout
    name : str
        The group's name in the layout.
    p : SegmentationParams
    counters : collections.Counter
        The segmenter's counters (this group's are named ``<group>.<counter>``).
    """

    def __init__(self, layout: Layout, name: str, p: SegmentationParams, counters: Counter):
        sensors = layout.sensors_in(name)
        self.name = name
        self.ids = [s.id for s in sensors]
        self.rate = layout.group(name).rate_hz
        self.k = np.array([s.k_pm_per_ue for s in sensors])
        self.rails = np.array([s.rail for s in sensors])
        self.x = np.array([s.x_m for s in sensors])
        self.faulty = np.array([s.faulty for s in sensors])
        self.is_foot = np.array([s.mount == "foot" for s in sensors])
        self.block_len = max(1, round(p.block_s * self.rate))
        self.block_s = self.block_len / self.rate
        step = max(1, int(self.rate // p.detect_rate_hz))
        self.step = step if self.block_len % step == 0 else 1  # detection grid: every step-th sample
        self.detect_len = self.block_len // self.step
        self.process_len = math.ceil(p.process_s * self.rate)
        self.counter = {c: f"{name}.{c}" for c in GROUP_COUNTERS}
        self.due = sys.maxsize  # processed once data up to this sample index is in
        self.stream = GroupStream(name, self.rate, len(sensors), self.block_len,
                                  math.ceil(p.ring_s * self.rate), math.ceil(p.reorder_s * self.rate),
                                  p.clock_jump_tol_s, math.ceil(p.restart_gap_s * self.rate), counters)
        self.history = BlockHistory(len(sensors), math.ceil((p.ring_s + p.baseline_fit_s) / self.block_s),
                                    self.detect_len)
        # a batch is written in pieces of at most a quarter ring, each processed before the next
        self.piece_len = max(self.block_len, (self.stream.ring_len // 4) // self.block_len * self.block_len)

    def stats(self, values: np.ndarray) -> BlockStats:
        """Statistics per block over the detection grid (absolute index multiple of ``step``)."""
        return block_stats(values[::self.step], self.detect_len)

    def block_end(self, index: float) -> int:
        """End of the block holding sample ``index`` (fractional: the sample after it)."""
        return math.ceil(index / self.block_len - 1e-9) * self.block_len

    def processed_past(self, t_s: float) -> bool:
        """Has every sample up to time ``t_s`` been processed?"""
        s = self.stream
        return s.started and math.floor(s.index_of(t_s) + 1e-9) < s.next_block

    def status_before(self, t_s: float, p: SegmentationParams) -> np.ndarray:
        """Grating status codes (see :mod:`.health`) from the ``baseline_fit_s`` of quiet
        track before ``t_s``, shape (m,)."""
        lo = t_s - p.baseline_fit_s
        return grating_status(self.history.lost_fraction(lo, t_s), self.history.max_ptp(lo, t_s),
                              self.faulty, p.dead_lost_fraction, p.stuck_pm * 1e-3)
