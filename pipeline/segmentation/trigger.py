"""The passage trigger on quiet track, and the stretches its baselines leave out.

The trigger compares the ``trigger_rank``-largest foot strain (block maxima) with the idle
baseline of the block's epoch (0.5 s, fixed per epoch: :meth:`BlockHistory.idle_reference`).
Passages are left out of later baseline fits; after a passage capped at
``max_passage_s`` the level that held it open is taken as the unloaded reading at once.
"""

from __future__ import annotations

import numpy as np

from pipeline.segmentation.baseline import BlockStats
from pipeline.segmentation.groups import SamplingGroup
from pipeline.segmentation.params import SegmentationParams
from pipeline.segmentation.stream import Run


def activity_reaches(strain_ue: np.ndarray, columns: np.ndarray, rank: int, level_ue: float) -> np.ndarray:
    """Does the ``rank``-largest strain of each row (shape (K, m)) over ``columns`` (bool,
    shape (m,); NaN counts as no strain) reach ``level_ue``?  bool, shape (K,); the
    largest of fewer columns than ``rank`` is their smallest, and no column reaches nothing.

    The ``rank``-largest value reaches a level exactly when ``rank`` values do: counted,
    not sorted out.
    """
    reached = np.count_nonzero((strain_ue >= level_ue) & columns, axis=1)
    return reached >= max(1, min(rank, np.count_nonzero(columns)))


class Trigger:
    """Trigger state of the foot group between passages.

    Parameters
    ----------
    foot : SamplingGroup
    params : SegmentationParams
    usable : np.ndarray
        bool, shape (m,): foot gratings the trigger looks at.
    scale : np.ndarray
        Microstrain per nm of every foot column, shape (m,).
    """

    def __init__(self, foot: SamplingGroup, params: SegmentationParams, usable: np.ndarray, scale: np.ndarray):
        self.foot = foot
        self.params = params
        self.usable = usable
        self.scale = scale
        # the trigger's idle baseline is fixed per epoch of this many blocks
        self._epoch_blocks = max(1, round(0.5 / foot.block_s))
        self._epoch_ref: tuple[int, np.ndarray | None] = (-1, None)
        self.closed_intervals: list[tuple[float, float]] = []  # excluded from baseline fits
        self._idle_exclusions: list[tuple[float, float]] = []  # ... and from the idle baseline

    @property
    def idle(self) -> np.ndarray | None:
        """The latest idle baseline found, nm, shape (m,) (None before any)."""
        return self._epoch_ref[1]

    def _idle_reference(self, epoch: int) -> np.ndarray | None:
        """Trigger baseline of one epoch (the last one found when no quiet block is left)."""
        if self._epoch_ref[0] != epoch:
            foot = self.foot
            t_epoch = foot.stream.time_of(epoch * self._epoch_blocks * foot.block_len)
            ref = foot.history.idle_reference(t_epoch, self.params.pre_trigger_s,
                                              self.params.baseline_tau_s, self._idle_exclusions)
            self._epoch_ref = (epoch, ref if ref is not None else self._epoch_ref[1])
        return self._epoch_ref[1]

    def find(self, run: Run, stats: BlockStats, pos: int) -> int | None:
        """First block (offset in the run, >= pos) whose activity reaches ``trigger_on_ue``."""
        bl = self.foot.block_len
        first_block = run.start_index // bl
        n_blocks = stats.maximum.shape[0]
        k = pos
        while k < n_blocks:
            epoch = (first_block + k) // self._epoch_blocks
            stop = min(n_blocks, (epoch + 1) * self._epoch_blocks - first_block)
            ref = self._idle_reference(epoch)
            if ref is not None:
                strain_max = (stats.maximum[k:stop] - ref) * self.scale
                hit = np.flatnonzero(activity_reaches(strain_max, self.usable, self.params.trigger_rank,
                                                      self.params.trigger_on_ue))
                if hit.size:
                    return k + int(hit[0])
            k = stop
        return None

    def passage_closed(self, t_start: float, t_end: float, capped: bool, t_close: float) -> None:
        """A passage from ``t_start`` to ``t_end`` (s, margins included) closed; a capped one
        at ``t_close``, its level becoming the unloaded reading."""
        horizon = t_start - self.params.ring_s - self.params.baseline_fit_s
        self.closed_intervals = [iv for iv in self.closed_intervals if iv[1] >= horizon]
        # after a capped passage the old level is gone: later fits start after it
        self.closed_intervals.append((-np.inf if capped else t_start, t_end))
        self._idle_exclusions = [iv for iv in self._idle_exclusions if iv[1] >= horizon]
        if capped:
            # the level that held the passage open becomes the new unloaded reading at once
            self._idle_exclusions.append((-np.inf, t_close))
            relearned = self.foot.history.idle_reference(t_close, 0.0, 0.2, [])
            self._epoch_ref = (-1, relearned if relearned is not None else self._epoch_ref[1])
        else:
            self._idle_exclusions.append((t_start, t_end))
            self._epoch_ref = (-1, self._epoch_ref[1])
