"""Progress events of an open passage: what the segmenter already knows for certain.

Each :class:`~.progress.ProgressStep` fixed by the passage loop becomes a
:class:`~schemas.messages.PassageProgress` once every group has processed it, counting only
axles whose windows are out; a step with no news has none (see :mod:`.progress` for the
bound).  Grating health is judged again every ``progress_health_s``.
"""

from __future__ import annotations

import numpy as np

from pipeline.segmentation.groups import SamplingGroup
from pipeline.segmentation.health import STATUS_NAMES, HealthSoFar
from pipeline.segmentation.params import SegmentationParams
from pipeline.segmentation.passage import Passage
from pipeline.segmentation.progress import ProgressStep
from pipeline.segmentation.records import direction_of, grating_health
from schemas.messages import PassageProgress, SensorHealth


class ProgressEmitter:
    """Turns the processed progress steps of a passage into its progress events.

    Parameters
    ----------
    site : str
    layout_id : int
    groups : dict
        Group name -> :class:`~.groups.SamplingGroup`, in layout order.
    foot : SamplingGroup
    params : SegmentationParams
    """

    def __init__(self, site: str, layout_id: int, groups: dict[str, SamplingGroup], foot: SamplingGroup,
                 params: SegmentationParams):
        self.site = site
        self.layout_id = layout_id
        self.groups = groups
        self.foot = foot
        self.params = params

    def events(self, p: Passage, steps: list[ProgressStep]) -> list[tuple[float, PassageProgress]]:
        """The progress events (and their times) of consecutive steps of passage ``p`` whose
        data every group has processed; a step with no news has none.

        Counts only axles whose windows are out; ``t_known_s`` never goes back."""
        p.open_steps -= len(steps)
        foot = self.foot
        index = np.array([step.index for step in steps])
        axles = np.array([step.axles for step in steps])
        bound = np.array([step.bound_rel_s for step in steps])
        # leading axles whose windows end before each step: a prefix, found on the running
        # maximum of the window ends (steps come in order, so the count only grows)
        ends = np.maximum.accumulate(np.array(p.window_ends, dtype=np.int64)) if p.window_ends else np.empty(0)
        ended = np.maximum.accumulate(np.maximum(np.minimum(np.searchsorted(ends, index, side="left"), axles),
                                                 p.windows_ended))
        p.windows_ended = int(ended[-1])
        published = np.minimum(ended, p.windows_out // 2)
        unpublished = published < axles
        if unpublished.any():
            t_mid = np.array([a.t_mid_s for a in p.axles])
            bound[unpublished] = np.minimum(bound[unpublished], t_mid[published[unpublished]])
        # strictly before the bound on the recording clock, whatever the rounding
        t_known = np.nextafter(foot.stream.times_of(p.trigger_index + bound * foot.rate), -np.inf)
        t_known = np.maximum.accumulate(np.maximum(t_known, p.t_known))
        p.t_known = float(t_known[-1])
        direction = direction_of(p.axles)
        out = []
        for step, known, n_published in zip(steps, t_known.tolist(), published.tolist()):
            if step.check_health or p.last_progress is None:
                p.health = self._health_so_far(p, step.t_s)
                p.health_state = [(h.sensor_id, h.status) for h in p.health]
            state = (known, n_published, direction if step.axles else None, p.health_state)
            if state != p.last_progress:
                p.last_progress = state
                out.append((step.t_s, PassageProgress(
                    passage_id=p.pid, site=self.site, layout_id=self.layout_id, t_known_s=known,
                    axles_published=n_published, direction=state[2], sensor_health=list(p.health))))
        return out

    def _health_so_far(self, p: Passage, t_s: float) -> list[SensorHealth]:
        """Gratings judged unusable from the passage start to ``t_s``, by the record's rule."""
        prm = self.params
        bad = []
        for g in self.groups.values():
            if not g.stream.started:
                continue
            if g.name not in p.health_tally:
                p.health_tally[g.name] = HealthSoFar(len(g.ids), p.t_start)
            tally = p.health_tally[g.name]
            tally.extend(g.history, t_s)
            status, lost = grating_health(tally.lost_fraction(g.history.block_len), tally.max_ptp(), g.faulty,
                                          p.group_state(g, self.foot, prm)[1], prm.dead_lost_fraction,
                                          prm.stuck_pm * 1e-3)
            bad += [SensorHealth(sensor_id=g.ids[i], status=STATUS_NAMES[status[i]], lost_fraction=float(lost[i]))
                    for i in np.flatnonzero(status).tolist()]
        return bad
