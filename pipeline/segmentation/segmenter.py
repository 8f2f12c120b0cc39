"""The streaming segmenter: the passage loop from frame batches to axles and window plans.

Data flow, decided per internal block (see :mod:`pipeline.segmentation.stream`) but
computed on runs of consecutive blocks at once:

* every group (:mod:`.groups`): block statistics into a :class:`BlockHistory` (baseline
  fits, health);
* foot group, quiet track: the trigger (:mod:`.trigger`) compares the
  ``trigger_rank``-largest foot strain (block maxima) with the idle baseline of the block's
  epoch; on a trigger the passage's unloaded reference is fixed by a line fit to the quiet
  blocks before the passage start, and the pulse finder replays the pre-trigger margin
  from the ring buffer;
* foot group, inside a passage (:mod:`.passage`): wheel pulses -> :class:`AxleTracker` ->
  axles; each completed axle plans two wheel windows; in a long passage the foot reference
  is refitted in the gaps between axles (:mod:`.refits`; the rest of the run is then looked
  at again with it); the passage ends after quiet track long enough for the train's speed
  (``end_gap_m / v``), or at the ``max_passage_s`` cap;
* at every progress step (``progress_s`` on the foot's absolute sample grid) of an open
  passage: the axles complete by then and a bound on the middle time of every axle still
  to come (:mod:`.progress`);
* after every run of any group (:mod:`.publish`): each group cuts its part of the windows
  it has processed, complete windows are published in order, then the progress events of
  the steps every group has processed (:mod:`.progress_events`: counting only axles whose
  windows end before the step), and a closed passage's record follows its last window and
  step.  A group is processed once ``process_s`` of new data is in, or earlier when
  something is due: in a passage the foot every 2.5 m of travel and when an axle may
  complete, every group at the end of a window waiting for its part.

Nothing depends on how the samples were split into ``feed`` calls (nor on when a group
was processed): each feed's events are returned sorted by their time (trigger, window
end, progress step, passage end).
"""

from __future__ import annotations

import math
import operator
import sys
from collections import Counter

import numpy as np

from pipeline.segmentation.axles import AxlePass, AxleTracker
from pipeline.segmentation.baseline import BlockStats, ReferenceLine
from pipeline.segmentation.groups import GROUP_COUNTERS, SamplingGroup
from pipeline.segmentation.health import OK
from pipeline.segmentation.params import SegmentationParams, parse_train
from pipeline.segmentation.passage import Passage
from pipeline.segmentation.progress import ProgressStep, entry_gratings, least_travel_s
from pipeline.segmentation.publish import Event, Publisher
from pipeline.segmentation.pulses import PulseFinder, PulseSpan, pulse_centroids
from pipeline.segmentation.records import direction_of
from pipeline.segmentation.refits import Refitter
from pipeline.segmentation.stream import Run, all_set
from pipeline.segmentation.trigger import Trigger, activity_reaches
from pipeline.segmentation.windows import WindowPlan, window_span
from schemas.keys import passage_id as make_passage_id
from schemas.layout import Layout
from schemas.messages import PassageStarted

_BY_TIME_THEN_SEQUENCE = operator.itemgetter(0, 1)  # of a (time, sequence, event) item
_AXLE_LOOK_M = 2.5  # an open passage's foot data is looked at at least every this much travel
_COUNTERS = ("malformed_batches", "passages", "passages_capped", "passages_without_axles",
             "axles", "axles_split_pulses", "windows", "windows_clipped", "windows_forced",
             "dropped_pulse_clusters")


class Segmenter:
    """Streaming trigger and segmentation of one site's frame batches.

    Parameters
    ----------
    layout : schemas.layout.Layout
        The site layout; exactly one group must hold the ``foot`` gratings.
    params : SegmentationParams, optional
    train : dict, optional
        A ``trackside.train/1`` dict (``train_id``, ``wheel_diameter_m``,
        ``axles_per_vehicle``); used for every passage of this segmenter.
    clock : dict, optional
        Group name to the (sample index, time s) a live segmenter's clock counted from
        (``PassageRecord.clock`` of a recording): a replay starts its clocks there instead
        of at its first batch, so its times, and every verdict on them, are the live ones.

    Notes
    -----
    Feed the groups interleaved in time (as the interrogator sends them).  A wheel window
    is published once every group has delivered data past its end, so a group that lags
    only delays windows; a group fed much later than ``ring_s`` loses its part of them.

    Events of one call come sorted by time (trigger, window end, progress step, passage
    end); a window, progress or record that waited for another group can follow a later
    event of an earlier call.  :class:`PassageProgress` events keep the promise of
    :mod:`pipeline.segmentation` (the ``t_known_s`` bound is in :mod:`.progress`).
    A trigger without axles (a knock, a step in the readings) still gets its
    :class:`PassageRecord` (``axle_count`` 0, ``degraded`` says why) so that whoever opened
    something on :class:`PassageStarted` can close it.  The trigger arms once 1.5 s of
    quiet track have been seen.  After :meth:`flush` the segmenter is spent.
    """

    def __init__(self, layout: Layout, params: SegmentationParams | None = None,
                 train: dict | None = None, clock: dict[str, tuple[int, float]] | None = None):
        self.layout = layout
        self.params = params if params is not None else SegmentationParams()
        self.train = parse_train(train)
        self._train_facts = train
        self._counters: Counter = Counter()
        self._layout_id = layout.layout_id()
        self._groups = {g.name: SamplingGroup(layout, g.name, self.params, self._counters)
                        for g in layout.groups}
        for name, anchor in (clock or {}).items():
            if name in self._groups:
                self._groups[name].stream.seed_anchor = anchor
        feet = [g for g in self._groups.values() if g.is_foot.any()]
        if len(feet) != 1:
            raise ValueError(f"layout {layout.site!r}: the foot gratings must form exactly one "
                             f"sampling group, found them in {[g.name for g in feet]}")
        self._foot = feet[0]
        foot = self._foot
        self._foot_usable = foot.is_foot & ~foot.faulty
        self._foot_scale = 1000.0 / foot.k
        x_foot = foot.x[foot.is_foot]
        self._x_span = (float(x_foot.min()), float(x_foot.max()))
        self._x_mid = 0.5 * (self._x_span[0] + self._x_span[1])
        self._half_span = 0.5 * (self._x_span[1] - self._x_span[0])
        p = self.params
        self._trigger = Trigger(foot, p, self._foot_usable, self._foot_scale)
        self._pulses = PulseFinder(len(foot.ids), p.pulse_on_ue, p.pulse_off_ue, p.pulse_min_samples)
        self._passage: Passage | None = None
        self._refits = Refitter(foot, p, self._x_mid)
        step_blocks = max(1, round(p.progress_s / foot.block_s))
        self._progress_len = step_blocks * foot.block_len
        self._health_len = max(1, round(p.progress_health_s / (step_blocks * foot.block_s))) * self._progress_len
        self._out = Publisher(layout, self.train, p, self._groups, foot, self._foot_usable, self._refits,
                              self._counters, math.ceil(2 * p.ring_s / (step_blocks * foot.block_s)))
        self._max_speed = p.max_speed_kmh / 3.6
        self._speed_factor = 1 + p.speed_margin  # an unseen axle's speed over its train's last one
        # an ended pulse is seen up to one detection sample late
        self._slack_m = self._max_speed * foot.step / foot.rate
        self._n_passages = 0
        for name in self._groups:
            for c in GROUP_COUNTERS:
                self._counters[f"{name}.{c}"] += 0
        for c in _COUNTERS:
            self._counters[c] += 0

    # ------------------------------------------------------------------ public API
    @property
    def counters(self) -> dict[str, int]:
        """Counts of batches, data problems, passages, axles and windows (for /metrics)."""
        return dict(sorted(self._counters.items()))

    def feed(self, group: str, first_sample_index: int, t0_s: float,
             wavelengths_nm: np.ndarray) -> list[Event]:
        """Take one batch of one group; return the events it completes, in time order.

        Parameters
        ----------
        group : str
            Sampling group name from the layout.
        first_sample_index : int
            Index of the batch's first frame on the group's sample clock.
        t0_s : float
            Time of that frame, s.
        wavelengths_nm : np.ndarray
            Peak wavelengths, nm, shape (n, n_sensors_of_group), NaN = lost peak.

        Raises
        ------
        ValueError
            Unknown group, or a batch of the wrong shape or type (counted as malformed).
        """
        g = self._groups.get(group)
        if g is None:
            self._counters["malformed_batches"] += 1
            raise ValueError(f"unknown sampling group {group!r}; the layout has {list(self._groups)}")
        values = self._checked(g, first_sample_index, t0_s, wavelengths_nm)
        self._counters[g.counter["batches"]] += 1
        self._counters[g.counter["samples"]] += values.shape[0]
        events: list[tuple[float, int, Event]] = []
        first = int(first_sample_index)
        for lo in range(0, values.shape[0], g.piece_len):
            part = values[lo:lo + g.piece_len]
            t_part = float(t0_s) + lo / g.rate
            if g.stream.write(first + lo, t_part, part) == "restart":
                events += self._restart(g)
                g.stream.write(first + lo, t_part, part)
            events += self._drain(g, final=False)
        return self._sorted(events) if events else []

    def flush(self) -> list[Event]:
        """End of stream: process partial blocks, close an open passage, emit everything."""
        events: list[tuple[float, int, Event]] = []
        for g in self._groups.values():
            events += self._drain(g, final=True)
        if self._passage is not None:
            events += self._close(self._passage.last_active, "stream ended during the passage")
        events += self._out.emit_ready(force=True)
        return self._sorted(events)

    # ------------------------------------------------------------------ input checks
    def _checked(self, g: SamplingGroup, first: int, t0_s: float, wavelengths_nm) -> np.ndarray:
        def bad(reason: str) -> ValueError:
            self._counters["malformed_batches"] += 1
            return ValueError(f"batch of group {g.name!r}: {reason}")

        values = np.asarray(wavelengths_nm)
        if values.ndim != 2:
            raise bad(f"wavelengths must be 2-D (frames, sensors), got shape {values.shape}")
        if values.shape[1] != len(g.ids):
            raise bad(f"has {values.shape[1]} sensor columns, the layout has {len(g.ids)}")
        if values.shape[0] == 0:
            raise bad("has no frames")
        if values.dtype.kind not in "fiu":
            raise bad(f"wavelengths must be numbers, got dtype {values.dtype}")
        if isinstance(first, bool) or not isinstance(first, (int, np.integer)) or first < 0:
            raise bad(f"first_sample_index must be a non-negative integer, got {first!r}")
        if not isinstance(t0_s, (int, float, np.floating, np.integer)) or not math.isfinite(t0_s):
            raise bad(f"t0_s must be a finite number, got {t0_s!r}")
        return values.astype(np.float64, copy=False)


    @staticmethod
    def _sorted(events: list[tuple[float, int, Event]]) -> list[Event]:
        return [e for _, _, e in sorted(events, key=_BY_TIME_THEN_SEQUENCE)]

    # ------------------------------------------------------------------ runs of blocks
    def _drain(self, g: SamplingGroup, final: bool) -> list[tuple[float, int, Event]]:
        events: list[tuple[float, int, Event]] = []
        s = g.stream
        if not final and s.started and s.received_end - s.next_block < g.process_len and s.received_end < g.due:
            return events
        while (run := g.stream.next_ready_run(final)) is not None:
            stats = g.stats(run.values)
            # on a full-rate detection grid the block statistics have counted every NaN already
            nan = int(stats.lost.sum()) if g.step == 1 else int(np.count_nonzero(np.isnan(run.values)))
            self._counters[g.counter["nan_samples"]] += nan - run.missing_rows * len(g.ids)
            starts = run.start_index + g.block_len * np.arange(stats.mean.shape[0])
            mid = starts + 0.5 * g.block_len
            g.history.push(g.stream.times_of(mid), mid, stats)
            if g is self._foot:
                events += self._foot_run(run, stats)
            events += self._out.emit_ready(force=False)
        self._set_dues()
        return events

    def _set_dues(self) -> None:
        """Where each group must be processed without waiting for ``process_s`` of data:
        in a passage the foot every 2.5 m of travel and when an axle may complete (and its
        window end), every group at the end of a window waiting for its part (sample
        index, rounded up to whole blocks)."""
        foot = self._foot
        for g in self._groups.values():
            g.due = sys.maxsize
        p = self._passage
        if p is not None and foot.stream.started:
            hint = p.tracker.velocity_hint
            speed = abs(hint) if hint else self._max_speed
            # an axle's first pulses must be in well before it completes (3.5 m after its
            # first pulse ended): look every 2.5 m of travel
            foot.due = foot.block_end(foot.stream.next_block + _AXLE_LOOK_M / speed * foot.rate)
            if p.next_check is not None:
                # an axle completing then has its window end this much later: one run for both
                late_s = max(0.0, self.params.window_margin_m - self.params.finalize_m) / speed
                foot.due = min(foot.due, foot.block_end(p.trigger_index + (p.next_check + late_s) * foot.rate))
        for plan in self._out.windows:
            for g in self._groups.values():
                if g.name not in plan.parts and g.stream.started:
                    last = plan.foot_range[1] if g is foot else g.stream.index_of(plan.t_hi_s)
                    g.due = min(g.due, g.block_end(last + 1))

    def _restart(self, g: SamplingGroup) -> list[tuple[float, int, Event]]:
        self._counters[f"{g.name}.restarts"] += 1
        events = self._drain(g, final=True)
        if g is self._foot and self._passage is not None:
            events += self._close(self._passage.last_active, "stream restarted (sample index jump)")
        g.stream.reset()
        return events




    def _foot_run(self, run: Run, stats: BlockStats) -> list[tuple[float, int, Event]]:
        foot = self._foot
        bl = foot.block_len
        n_blocks = stats.maximum.shape[0]
        events: list[tuple[float, int, Event]] = []
        pos = 0
        while pos < n_blocks:
            if self._passage is None:
                hit = self._trigger.find(run, stats, pos)
                if hit is None:
                    break
                events += self._open(run.start_index + hit * bl)
                lo = self._passage_replay_start()
                pos = max(0, (lo - run.start_index) // bl)
                if lo < run.start_index:  # the margin before this run comes from the ring
                    before = foot.stream.read(lo, run.start_index)
                    # no end check runs before the trigger block, so this cannot close
                    _, more = self._passage_run(lo, before, foot.stats(before))
                    events += more
            rest = BlockStats(*(a[pos:] for a in (stats.mean, stats.maximum, stats.minimum, stats.lost)))
            closed_at, more = self._passage_run(run.start_index + pos * bl, run.values[pos * bl:], rest)
            events += more
            if closed_at is None:
                break
            pos = (closed_at - run.start_index) // bl
        return events

    # ------------------------------------------------------------------ passages
    def _open(self, trigger_index: int) -> list[tuple[float, int, Event]]:
        prm = self.params
        foot = self._foot
        t_trigger = foot.stream.time_of(trigger_index)
        t_start = max(t_trigger - prm.pre_trigger_s, foot.stream.first_time_s)
        self._n_passages += 1
        self._counters["passages"] += 1
        pid = make_passage_id(self.layout.site, t_start)
        exclude = list(self._trigger.closed_intervals)
        status = foot.status_before(t_start, prm)
        tracker = AxleTracker(self._x_span[0], self._x_span[1], prm.min_axle_gratings,
                              prm.axle_split_m, prm.pulse_dip_m, prm.finalize_m, prm.min_speed_kmh / 3.6,
                              self._max_speed, self._slack_m, foot.rails)
        reference = foot.history.reference(t_start, prm.baseline_fit_s, exclude)
        idle = self._trigger.idle
        unknown = np.isnan(reference.level_nm) & ~np.isnan(idle)
        if unknown.any():  # no quiet track before this passage: hold the trigger's baseline
            reference = ReferenceLine(np.where(unknown, idle, reference.level_nm),
                                      reference.slope_nm_per_sample, reference.index_ref)
        p = Passage(key=self._n_passages, pid=pid, t_start=t_start, t_trigger=t_trigger,
                     trigger_index=trigger_index, exclude=exclude, tracker=tracker,
                     foot_reference=reference,
                     foot_enabled=self._foot_usable & (status == OK),
                     start_status={foot.name: status},
                     foot_lost=np.zeros(len(foot.ids), dtype=np.int64),
                     foot_ptp=np.full(len(foot.ids), -np.inf),
                     last_active=t_trigger,
                     reference_index=foot.stream.index_of(t_start),
                     counters_at_start=dict(self._counters))
        p.entry = {d: entry_gratings(foot.x, foot.rails, p.foot_enabled, self._x_mid, d) for d in (1, -1)}
        self._passage = self._out.passages[p.key] = p
        self._pulses.reset()
        return [self._out.event(t_trigger, PassageStarted(passage_id=pid, site=self.layout.site,
                                                      layout_id=self._layout_id, t_start_s=t_start,
                                                      train=self._train_facts))]

    def _passage_replay_start(self) -> int:
        """First block of the pre-trigger margin, which the pulse finder replays."""
        foot = self._foot
        lo = math.floor(foot.stream.index_of(self._passage.t_start))
        return max(lo - lo % foot.block_len, foot.stream.received_end - foot.stream.ring_len)


    def _foot_strain(self, index: np.ndarray, column: np.ndarray, values: np.ndarray,
                     ref: ReferenceLine) -> np.ndarray:
        """Strain of foot samples ``(index, column)`` against reference ``ref``, microstrain."""
        drift = ref.slope_nm_per_sample[column] * (index - ref.index_ref[column])
        return (values - ref.level_nm[column] - drift) * self._foot_scale[column]

    def _passage_run(self, start: int, values: np.ndarray,
                     stats: BlockStats) -> tuple[int | None, list[tuple[float, int, Event]]]:
        """Advance the open passage over a run of foot blocks.

        The run is taken in stretches: a stretch ends after the block in which the
        passage's reference was refitted, and the rest is looked at again with the new one.

        Returns
        -------
        closed_at : int or None
            Sample index just after the block in which the passage closed.
        events : list
        """
        bl = self._foot.block_len
        n_blocks = stats.maximum.shape[0]
        events: list[tuple[float, int, Event]] = []
        pos = 0
        while pos < n_blocks:
            stop_at, more = self._passage_stretch(
                start + pos * bl, values[pos * bl:],
                BlockStats(*(a[pos:] for a in (stats.mean, stats.maximum, stats.minimum, stats.lost))))
            events += more
            if stop_at is None:
                break
            if self._passage is None:
                return stop_at, events
            pos = (stop_at - start) // bl
        return None, events

    def _passage_stretch(self, start: int, values: np.ndarray,
                         stats: BlockStats) -> tuple[int | None, list[tuple[float, int, Event]]]:
        """Advance the open passage until it closes, its reference moves, or the run ends.

        Returns
        -------
        stop_at : int or None
            Sample index just after the block in which the passage closed or its reference
            was refitted (None: the whole run was taken).
        events : list
        """
        p = self._passage
        prm = self.params
        foot = self._foot
        s = foot.stream
        bl = foot.block_len
        n_blocks = stats.maximum.shape[0]
        # each block's start and end: the K + 1 block edges, every value taken once
        edges = start + bl * np.arange(n_blocks + 1)
        block_start, block_end = edges[:-1], edges[1:]
        t_edges = s.times_of(edges)
        t_first, t_next = t_edges[:-1], t_edges[1:]
        ref = p.foot_reference
        ref_edges = ref.at(edges)
        ref_a, ref_b = ref_edges[:-1], ref_edges[1:]
        strain_hi = (stats.maximum - np.minimum(ref_a, ref_b)) * self._foot_scale
        strain_lo = (stats.minimum - np.maximum(ref_a, ref_b)) * self._foot_scale
        step, n_detect = foot.step, foot.detect_len
        rows = np.arange(n_detect) * step

        def cell_strain(b: np.ndarray, c: np.ndarray) -> np.ndarray:
            index = block_start[b][:, None] + rows
            return self._foot_strain(index, c[:, None], values[(b * bl)[:, None] + rows, c[:, None]], ref)

        def sample_strain(index: np.ndarray, column: np.ndarray) -> np.ndarray:
            return self._foot_strain(index, column, s.read_samples(index, column), ref)

        # the pulse finder counts on the detection grid; centroids use every sample
        grid = self._pulses.run(start // step, n_detect, strain_lo, strain_hi, stats.lost,
                                p.foot_enabled, cell_strain)
        spans = PulseSpan(grid.column, grid.start * step, grid.end * step)
        if spans.end.size:
            centroid = pulse_centroids(spans, sample_strain, prm.pulse_off_ue, step)
            # the tracker works in seconds since the trigger, counted in samples, so speeds
            # do not depend on which batch set the clock
            pulse_time = (centroid - p.trigger_index) / foot.rate
            pulse_span = (np.stack([spans.start, spans.end], axis=1) - p.trigger_index) / foot.rate
            pulse_block = (spans.end - start) // bl
        else:
            pulse_time = pulse_block = np.empty(0)
            pulse_span = np.empty((0, 2))
        cut = np.searchsorted(pulse_block, np.arange(n_blocks + 1), side="left")
        p.tracker.offer(foot.x[spans.column], pulse_time, spans.column, pulse_span)
        active = activity_reaches((stats.maximum - ref_a) * self._foot_scale, p.foot_enabled, prm.trigger_rank,
                                  prm.trigger_off_ue)
        all_lost = (stats.lost == n_detect)[:, self._foot_usable].all(axis=1)
        block_s = foot.block_s
        events: list[tuple[float, int, Event]] = []
        closed_at = None
        reason = None
        stop_at = None
        k = 0
        # the per-block decisions run on plain Python numbers
        cut_l, t_next_l = cut.tolist(), t_next.tolist()
        after_trigger_l = (block_start >= p.trigger_index).tolist()
        over_cap_l = (t_first - p.t_start > prm.max_passage_s).tolist()
        quiet_l = (~active).tolist()
        all_lost_l, block_start_l = all_lost.tolist(), block_start.tolist()
        rel_next = (block_end - p.trigger_index) / foot.rate
        rel_next_l = rel_next.tolist()
        # blocks that lost most samples of both rails' entry gratings, per travel direction
        mostly_lost = 2 * stats.lost > n_detect
        blind = {d: mostly_lost[:, e.columns].all(axis=1) for d, e in p.entry.items()}
        blind_l = (blind[1] | blind[-1]).tolist()
        step_l = ((block_end % self._progress_len == 0) & (block_end > p.trigger_index)).tolist()
        # progress steps: at each, the facts that change only with the axles and the
        # lost-data bounds (see Passage.step_facts) and the tracker's bound; their bounds
        # are worked out for all of them after the loop (_queue_steps)
        facts = None
        step_at: list[int] = []
        step_facts: list[tuple] = []
        step_pooled: list[float] = []
        for k in range(n_blocks):
            a, b = cut_l[k], cut_l[k + 1]
            if b > a:
                p.tracker.release(b)
            t_now, rel_now = t_next_l[k], rel_next_l[k]
            if (b > a and p.next_check is None) or (p.next_check is not None and rel_now >= p.next_check):
                axles, p.next_check = p.tracker.update(rel_now)
                for axle in axles:
                    self._add_axle(p, axle)
                if p.reference_moved:
                    p.reference_moved = False
                    stop_at = block_start_l[k] + bl
            if not all_lost_l[k]:
                if quiet_l[k]:
                    p.quiet_s += block_s
                else:
                    p.quiet_s = 0.0
                    p.last_active = t_now
            if blind_l[k]:
                p.blind((block_start_l[k] - p.trigger_index) / foot.rate, [d for d in (1, -1) if blind[d][k]],
                        self._slack_m, self._max_speed)
                facts = None
            if step_l[k]:
                if facts is None or facts[0] != len(p.axles):
                    facts = p.step_facts(prm.pulse_lag_m, self._slack_m)
                step_at.append(k)
                step_facts.append(facts)
                step_pooled.append(p.tracker.earliest_middle_s())
            if after_trigger_l[k]:
                if p.quiet_s >= prm.quiet_min_s and p.quiet_s >= p.quiet_needed(rel_now, prm):
                    closed_at = block_start_l[k] + bl
                    reason = None if p.axles or p.tracker.pending else "no axle found (false trigger)"
                    break
                if over_cap_l[k]:
                    closed_at = block_start_l[k] + bl
                    reason = (f"passage longer than the {prm.max_passage_s:g} s cap: closed and the "
                              f"unloaded baseline relearned")
                    break
            if stop_at is not None:
                break
        if step_at:
            self._queue_steps(p, np.array(step_at), step_facts, step_pooled, block_end, t_next, rel_next)
        # the blocks taken from the passage start on: usually all of them (one slice)
        after_start = t_first[:k + 1] >= p.t_start
        counted = slice(0, k + 1) if all_set(after_start) else np.flatnonzero(after_start)
        lost = stats.lost[counted]
        p.foot_lost += lost.sum(axis=0)
        p.foot_samples += len(lost) * n_detect
        p.foot_ptp = np.fmax(p.foot_ptp, np.fmax.reduce(stats.maximum[counted] - stats.minimum[counted],
                                                        axis=0, initial=-np.inf))
        if closed_at is not None:
            capped = reason is not None and reason.startswith("passage longer")
            if capped:
                self._counters["passages_capped"] += 1
            events += self._close(p.last_active if not capped else t_now, reason, capped=capped)
            return closed_at, events
        if stop_at is not None:
            # the trigger state after this stretch's last block, from the old reference
            self._pulses.rewind(k + 1)
        return stop_at, events

    # ------------------------------------------------------------------ progress
    def _queue_steps(self, p: Passage, at: np.ndarray, facts: list[tuple], pooled: list[float],
                     block_end: np.ndarray, t_next: np.ndarray, rel_next: np.ndarray) -> None:
        """Queue the progress steps at the ends of blocks ``at`` (offsets in the stretch,
        shape (s,)) of passage ``p``, each with its step facts and the tracker's bound then.

        An unseen axle's speed is at most the last axle's (plus the margin), growing by at
        most the largest acceleration since, and never above the top speed (any speed up
        to it before the first axle); see :mod:`.progress` for the bound."""
        prm = self.params
        n_axles, v_last, t_last, distance, blind_bound = zip(*facts)
        rel = rel_next[at]
        known = np.array([v is not None for v in v_last])
        speed = np.full(at.size, self._max_speed)
        if known.any():
            grown = (self._speed_factor * np.array(v_last, dtype=float)[known]
                     + prm.max_accel_mps2 * np.maximum(rel[known] - np.array(t_last)[known], 0.0))
            speed[known] = np.minimum(self._max_speed, grown)
        unseen = rel + least_travel_s(np.array(distance), speed, prm.max_accel_mps2, self._max_speed)
        bound = np.minimum(np.minimum(unseen, pooled), blind_bound)
        index = block_end[at]
        t_step = t_next[at]
        self._out.steps += [ProgressStep(p.key, i, t, n, b, check) for i, t, n, b, check in zip(
            index.tolist(), t_step.tolist(), n_axles, bound.tolist(), (index % self._health_len == 0).tolist())]
        p.open_steps += at.size
        p.last_step_t = float(t_step[-1])





    def _add_axle(self, p: Passage, axle: AxlePass) -> None:
        prm = self.params
        if p.axles and np.sign(axle.velocity_mps) != np.sign(p.axles[0].velocity_mps):
            p.notes.append(f"axle {len(p.axles) + 1} moved against the train's direction")
        p.axles.append(axle)
        self._counters["axles"] += 1
        index = len(p.axles)
        self._refits.refit_foot(p)
        if len(axle.rails) < 2:
            p.notes.append(f"axle {index} seen on the {axle.rails[0]} rail only")
        direction = direction_of(p.axles)
        foot = self._foot
        # the foot sample range comes from sample counts since the trigger, so it does not
        # depend on which batch set the clock; other groups map through time
        rel_lo, rel_hi, clipped = window_span(axle.t_mid_s, axle.velocity_mps, self._half_span,
                                              prm.window_margin_m, prm.max_window_s)
        foot_range = (math.ceil(p.trigger_index + rel_lo * foot.rate - 1e-9),
                      math.floor(p.trigger_index + rel_hi * foot.rate + 1e-9))
        t_mid = foot.stream.time_of(p.trigger_index + axle.t_mid_s * foot.rate)
        t_lo = foot.stream.time_of(p.trigger_index + rel_lo * foot.rate)
        t_hi = foot.stream.time_of(p.trigger_index + rel_hi * foot.rate)
        p.axle_times.append(t_mid)
        p.window_ends.append(foot_range[1])
        if clipped:
            self._counters["windows_clipped"] += 2
            p.notes.append(f"axle {index}: wheel windows clipped to {prm.max_window_s:g} s "
                           f"(train slower than the array can hold)")
        for side in ("left", "right"):
            self._out.windows.append(WindowPlan(
                passage_key=p.key, axle_index=index, side=side,
                rail=self.layout.side_rail(side, direction), t_center_s=t_mid,
                speed_kmh=abs(axle.velocity_mps) * 3.6, t_lo_s=t_lo, t_hi_s=t_hi,
                foot_range=foot_range, foot_reference=p.foot_reference, refits=len(p.refits)))
            p.open_windows += 1
        p.last_window_end = max(p.last_window_end, t_hi)

    def _close(self, last_active: float, reason: str | None,
               capped: bool = False) -> list[tuple[float, int, Event]]:
        p = self._passage
        axles, _ = p.tracker.update(np.inf, final=True)
        for axle in axles:
            self._add_axle(p, axle)
        self._counters["dropped_pulse_clusters"] += p.tracker.dropped_clusters
        self._counters["axles_split_pulses"] += len(p.tracker.split_pulses)
        for k, (count, farthest) in sorted(p.tracker.split_pulses.items()):
            # a wheel's unloading dip (a flat, a light wheel) is a fact of the wheel, not bad data
            p.observations.append(f"axle {k}: {count} pulse{'s' * (count != 1)} up to {farthest:.2f} m from it "
                                  f"(closer than "
                           f"axle_split_m {self.params.axle_split_m:g} m) taken as its own split pulses, "
                           f"not a new axle")
        if reason:
            p.notes.append(reason)
        if not p.axles:
            self._counters["passages_without_axles"] += 1
        p.t_end = max(last_active, p.t_trigger) + self.params.post_margin_s
        self._trigger.passage_closed(p.t_start, p.t_end, capped, last_active)
        self._out.closing.append(p)
        self._passage = None
        self._pulses.reset()
        return self._out.emit_ready(force=False)

    # ------------------------------------------------------------------ output






