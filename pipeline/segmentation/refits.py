"""Reference refits inside a long passage: the unloaded reading keeps drifting.

Between two axles far enough apart (a car's bogie gap, a wagon's middle) every grating is
unloaded for a while; once the reference's newest quiet data is ``refit_age_s`` old the
foot reference is refitted from those blocks (:func:`~.baseline.refit_reference`), and the
other groups' references follow refit by refit when their parts of later windows are cut.
"""

from __future__ import annotations

import numpy as np

from pipeline.segmentation.axles import AxlePass
from pipeline.segmentation.baseline import ReferenceLine, refit_reference
from pipeline.segmentation.groups import SamplingGroup
from pipeline.segmentation.params import SegmentationParams
from pipeline.segmentation.passage import Passage


class Refitter:
    """Refits of the passages' references.

    Parameters
    ----------
    foot : SamplingGroup
        The group of the foot gratings (its sample index is the passage's clock).
    params : SegmentationParams
    x_mid_m : float
        Middle of the foot array, m.
    """

    def __init__(self, foot: SamplingGroup, params: SegmentationParams, x_mid_m: float):
        self.foot = foot
        self.params = params
        self.x_mid = x_mid_m

    def gap_spans(self, gaps: list[tuple[AxlePass, AxlePass]], x_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """When each grating at ``x_m`` (shape (m,)) is unloaded between the two axles of
        each gap (earlier, later).

        From when the earlier axle is ``anchor_clear_m`` past the grating until the later
        one is that far before it, in seconds since the trigger, shapes (len(gaps), m)
        (at least one gap).
        """
        prev_t, prev_v, new_t, new_v = np.array([(prev.t_mid_s, prev.velocity_mps, new.t_mid_s, new.velocity_mps)
                                                 for prev, new in gaps]).T[:, :, None]
        dx = x_m - self.x_mid
        clear = self.params.anchor_clear_m
        lo = prev_t + (dx + np.copysign(clear, prev_v)) / prev_v
        hi = new_t + (dx - np.copysign(clear, new_v)) / new_v
        return lo, hi

    def refit_foot(self, p: Passage) -> None:
        """Refit the foot reference after the gap between the last two axles.

        Each grating is unloaded from when the earlier axle is ``anchor_clear_m`` past it
        until the later one is that far before it (a car's bogie gap, a wagon's middle);
        once the reference's newest quiet data is ``refit_age_s`` old, it is refitted
        (:meth:`refitted`); ``p.reference_moved`` then says so.
        """
        if len(p.axles) < 2:
            return
        prev, new = p.axles[-2], p.axles[-1]
        if np.sign(prev.velocity_mps) != np.sign(new.velocity_mps):
            return
        foot = self.foot
        (lo,), (hi,) = self.gap_spans([(prev, new)], foot.x)
        if not ((hi - lo) * foot.rate >= foot.block_len).any():
            return
        p.quiet_gaps.append((prev, new))
        anchor = p.trigger_index + float(hi.max()) * foot.rate
        if anchor - p.reference_index < self.params.refit_age_s * foot.rate:
            return
        p.reference_index = anchor
        p.refits.append((float(hi.max()), len(p.quiet_gaps)))
        p.foot_reference = self.refitted(p, foot, p.foot_reference, len(p.refits) - 1)
        p.reference_moved = True

    def refitted(self, p: Passage, g: SamplingGroup, base: ReferenceLine, refit: int) -> ReferenceLine:
        """Reference of group ``g`` refitted as refit number ``refit`` of the passage says.

        The line is fitted to the unloaded blocks of each grating in the ``baseline_fit_s``
        before the refit's newest quiet data (and the quiet track before the passage start
        when that is as recent).  Foot blocks are placed by sample index, the other groups'
        by time (their clocks meet the foot's only there).
        """
        prm = self.params
        foot = self.foot
        h = g.history
        anchor_s, n_gaps = p.refits[refit]
        if g is foot:
            def position(rel_s):
                return p.trigger_index + rel_s * foot.rate
            block_pos, half_block = h.index_mid, 0.5 * g.block_len
        else:
            def position(rel_s):
                return foot.stream.times_of(p.trigger_index + np.asarray(rel_s) * foot.rate)
            block_pos, half_block = h.t_mid, 0.5 * g.block_s
        fit_from = float(position(anchor_s - prm.baseline_fit_s))
        rows = np.flatnonzero(~np.isnan(h.t_mid) & (block_pos >= fit_from))
        rows = rows[np.argsort(h.index_mid[rows], kind="stable")]  # sample order: sums independent of the ring's wrap
        at_lo, at_hi = block_pos[rows] - half_block, block_pos[rows] + half_block
        before = h.in_interval(p.t_start - prm.baseline_fit_s, p.t_start, p.exclude)[rows]
        quiet = np.repeat(before[:, None], len(g.ids), axis=1)
        lo, hi = self.gap_spans(p.quiet_gaps[:n_gaps], g.x)
        lo, hi = position(lo), position(hi)
        recent = np.flatnonzero(hi.max(axis=1) >= fit_from)
        # only blocks inside a gap's widest span can be quiet for some grating
        in_span = (at_lo[:, None] >= lo[recent].min(axis=1)) & (at_hi[:, None] <= hi[recent].max(axis=1))
        for gap, spanned in zip(recent.tolist(), in_span.T):
            inside = np.flatnonzero(spanned)
            quiet[inside] |= (at_lo[inside, None] >= lo[gap]) & (at_hi[inside, None] <= hi[gap])
        # blocks unloaded for no grating add only zeros to the fit's sums: left out
        used = np.flatnonzero(quiet.any(axis=1))
        return refit_reference(base, h.index_mid[rows[used]], h.mean[rows[used]], quiet[used],
                               0.25 * prm.baseline_fit_s * g.rate)

    def group_reference(self, p: Passage, g: SamplingGroup, refits: int) -> ReferenceLine:
        """Reference of a non-foot group after the first ``refits`` refits, cached."""
        key = (g.name, refits)
        if key not in p.group_references:
            p.group_references[key] = (p.group_state(g, self.foot, self.params)[0] if refits == 0 else
                                       self.refitted(p, g, self.group_reference(p, g, refits - 1),
                                                     refits - 1))
        return p.group_references[key]
