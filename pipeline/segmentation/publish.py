"""Window cutting and publishing: each group cuts its part of a wheel window once it has
processed past the window's end; complete windows come out in order, then the progress
events of the steps every group has processed, and a closed passage's record follows its
last window and step.
"""

from __future__ import annotations

import bisect

import numpy as np

from pipeline.segmentation.groups import SamplingGroup
from pipeline.segmentation.health import OK
from pipeline.segmentation.params import SegmentationParams, TrainInfo
from pipeline.segmentation.passage import Passage
from pipeline.segmentation.progress import ProgressStep
from pipeline.segmentation.progress_events import ProgressEmitter
from pipeline.segmentation.records import axle_records, direction_of, passage_record, sensor_health, wheel_window
from pipeline.segmentation.refits import Refitter
from pipeline.segmentation.windows import GroupPart, WindowPlan, column_conversion, sample_range, strain_of
from schemas.layout import Layout
from schemas.messages import PassageProgress, PassageRecord, PassageStarted, WheelWindow

Event = PassageStarted | WheelWindow | PassageProgress | PassageRecord


def _positions(mask: np.ndarray) -> slice | np.ndarray:
    """Where ``mask`` (bool, shape (c,)) is set: a slice when that is one piece (a view
    when indexing), else the indices."""
    at = np.flatnonzero(mask)
    return slice(int(at[0]), int(at[-1]) + 1) if at.size and at[-1] - at[0] + 1 == at.size else at


class Publisher:
    """What the segmenter still owes: window plans, progress steps and closing passages.

    Parameters
    ----------
    layout : schemas.layout.Layout
    train : TrainInfo or None
    params : SegmentationParams
    groups : dict
        Group name -> :class:`~.groups.SamplingGroup`, in layout order.
    foot : SamplingGroup
    foot_usable : np.ndarray
        bool, shape (m,): foot gratings that count for the lost-peak note.
    refits : Refitter
        The other groups' references refitted as the foot's were.
    counters : collections.Counter
        The segmenter's counters.
    max_steps : int
        Queued progress steps beyond this many go out without waiting (a group that
        stopped delivering holds them back for at most twice the ring).
    """

    def __init__(self, layout: Layout, train: TrainInfo | None, params: SegmentationParams,
                 groups: dict[str, SamplingGroup], foot: SamplingGroup, foot_usable: np.ndarray,
                 refits: Refitter, counters, max_steps: int):
        self.layout = layout
        self.layout_id = layout.layout_id()
        self.train = train
        self.params = params
        self.groups = groups
        self.foot = foot
        self.others = [g for g in groups.values() if g is not foot]
        self.foot_usable = foot_usable
        self.refits = refits
        self.counters = counters
        self.progress = ProgressEmitter(layout.site, self.layout_id, groups, foot, params)
        self.windows: list[WindowPlan] = []
        self.steps: list[ProgressStep] = []
        self.closing: list[Passage] = []
        self.passages: dict[int, Passage] = {}  # open and closing ones, by key
        self.max_steps = max_steps
        self._sequence = 0

    def event(self, key_s: float, event: Event) -> tuple[float, int, Event]:
        """An event with its sort key (s) and sequence number (ties keep their order)."""
        self._sequence += 1
        return (key_s, self._sequence, event)

    def emit_ready(self, force: bool) -> list[tuple[float, int, Event]]:
        """Cut what every group has processed; publish complete windows, the progress events
        of processed steps and the records of finished passages (all when ``force``)."""
        events: list[tuple[float, int, Event]] = []
        overflow = len(self.windows) - self.params.max_pending_windows
        # every group cuts its part of every window it has processed, not only of the
        # first one waiting: a group that runs ahead must not overwrite its ring first
        for g in self.groups.values():
            both_sides: dict[tuple[int, int], tuple[int, np.ndarray]] = {}  # see _cut
            for i, plan in enumerate(self.windows):
                if g.name in plan.parts:
                    continue
                done = (g.stream.started and plan.foot_range[1] < g.stream.next_block if g is self.foot
                        else g.processed_past(plan.t_hi_s))
                if not (done or force or i < overflow):
                    break
                plan.forced |= not (done or force)
                plan.parts[g.name] = self._cut(plan, g, both_sides)
        while self.windows and len(self.windows[0].parts) == len(self.groups):
            plan = self.windows.pop(0)
            if plan.forced:
                self.counters["windows_forced"] += 1
                self.passages[plan.passage_key].notes.append(
                    f"axle {plan.axle_index} {plan.side}: window published before every group "
                    f"had delivered its data")
            events.append(self.event(plan.t_hi_s, self._window(plan)))
        ready = self._ready_steps(force)
        while ready:  # the ready steps, passage by passage
            key = self.steps[0].passage_key
            n = next((i for i, step in enumerate(self.steps[:ready]) if step.passage_key != key), ready)
            steps = self.steps[:n]
            del self.steps[:n]
            ready -= n
            events += [self.event(t, e) for t, e in self.progress.events(self.passages[key], steps)]
        while self.closing:
            p = self.closing[0]
            if p.open_windows or p.open_steps or not (
                    force or all(g.processed_past(p.t_end) for g in self.groups.values())):
                break
            self.closing.pop(0)
            del self.passages[p.key]
            events.append(self.event(max(p.t_end, p.last_window_end, p.last_step_t), self._record(p)))
        return events

    def _ready_steps(self, force: bool) -> int:
        """How many queued progress steps every group has processed (all when ``force``; a
        group that stopped delivering holds steps back for at most twice the ring)."""
        steps = self.steps
        foot = self.foot.stream

        def waiting(step: ProgressStep) -> bool:
            return not (foot.started and step.index <= foot.next_block
                        and all(g.processed_past(step.t_s) for g in self.others))

        forced = len(steps) if force else max(0, len(steps) - self.max_steps)
        if all(g.stream.linear_clock for g in self.groups.values()):
            # steps come in stream order: once one waits, every later one does
            return bisect.bisect_left(steps, True, lo=forced, key=waiting)
        return next((i for i in range(forced, len(steps)) if waiting(steps[i])), len(steps))

    def _cut(self, plan: WindowPlan, g: SamplingGroup,
             both_sides: dict[tuple[int, int], tuple[int, np.ndarray]]) -> GroupPart:
        """Group ``g``'s part of a window.

        Both wheels of an axle span the same samples against the same reference: the
        strain of both rails' gratings is converted at once (one read, one conversion),
        kept in ``both_sides`` (axle key -> first sample index, strain) for the other
        wheel cut in the same pass over the waiting windows, and each wheel takes its
        rail's columns: a read-only view where they are one piece (in the layout's order
        a rail's gratings are), so no consumer can change the other wheel's numbers."""
        p = self.passages[plan.passage_key]
        s = g.stream
        if not s.started:
            return GroupPart(0, plan.t_lo_s, [], np.empty((0, 0)))
        if g.name not in p.window_columns:  # the status is fixed for the passage
            status = p.group_state(g, self.foot, self.params)[1]
            columns = np.flatnonzero(status == OK)
            of_rail = {}
            for rail in set(g.rails.tolist()):
                at = _positions(g.rails[columns] == rail)
                of_rail[rail] = at, [g.ids[c] for c in columns[at]]
            p.window_columns[g.name] = columns, of_rail
        columns, of_rail = p.window_columns[g.name]
        at, ids = of_rail[plan.rail]
        axle_key = plan.passage_key, plan.axle_index
        if axle_key in both_sides:
            lo, strain = both_sides.pop(axle_key)
        else:
            if g is self.foot:
                reference = plan.foot_reference
                lo, hi = plan.foot_range
            else:
                reference = self.refits.group_reference(p, g, plan.refits)
                lo, hi = sample_range(plan.t_lo_s, plan.t_hi_s, s.index_of)
            if g.name not in p.conversions or p.conversions[g.name].reference is not reference:  # refitted
                p.conversions[g.name] = column_conversion(reference, columns, g.k)
            strain = strain_of(s.read(lo, hi + 1, columns), lo, p.conversions[g.name])
            strain.flags.writeable = False
            both_sides[axle_key] = lo, strain
        return GroupPart(lo, s.time_of(lo), list(ids), strain[:, at])

    def _window(self, plan: WindowPlan) -> WheelWindow:
        p = self.passages[plan.passage_key]
        p.open_windows -= 1
        p.windows_out += 1
        self.counters["windows"] += 1
        fields = dict(passage_id=p.pid, site=self.layout.site, layout_id=self.layout_id,
                      axle_index=plan.axle_index, side=plan.side, rail=plan.rail,
                      direction=direction_of(p.axles), t_center_s=plan.t_center_s,
                      speed_kmh=plan.speed_kmh,
                      wheel_diameter_m=self.train.wheel_diameter_m if self.train else None)
        parts = {name: plan.parts[name] for name in self.groups}
        return wheel_window(fields, parts, {name: g.rate for name, g in self.groups.items()})

    def _record(self, p: Passage) -> PassageRecord:
        prm = self.params
        notes = list(p.notes)
        health = []
        for g in self.groups.values():
            if g is self.foot and p.foot_samples:
                lost = p.foot_lost / p.foot_samples
                ptp = np.where(np.isfinite(p.foot_ptp), p.foot_ptp, np.nan)
            else:
                lost = g.history.lost_fraction(p.t_start, p.t_end)
                ptp = g.history.max_ptp(p.t_start, p.t_end)
            group_health, group_notes = sensor_health(g.ids, lost, ptp, g.faulty, p.start_status.get(g.name),
                                                      prm.dead_lost_fraction, prm.stuck_pm * 1e-3)
            health += group_health
            notes += group_notes
        for name in self.groups:
            for what in ("gaps", "clock_jumps", "late_batches", "duplicate_batches"):
                key = f"{name}.{what}"
                delta = self.counters[key] - p.counters_at_start.get(key, 0)
                if delta:
                    notes.append(f"{name}: {delta} {what.replace('_', ' ')} during the passage")
        if p.foot_samples:
            lost = p.foot_lost[self.foot_usable].sum() / (p.foot_samples * self.foot_usable.sum())
            if lost > prm.degraded_lost_fraction:
                notes.append(f"lost peaks: {100 * lost:.1f} % of foot samples")
        axles, accel = axle_records(p.axles, p.axle_times, prm.bogie_tolerance,
                                    self.train.axles_per_vehicle if self.train else None)
        fields = dict(passage_id=p.pid, site=self.layout.site, layout_id=self.layout_id,
                      t_start_s=p.t_start, t_end_s=p.t_end, direction=direction_of(p.axles),
                      train_id=self.train.train_id if self.train else None,
                      clock={g.name: g.stream.anchor_at(g.stream.index_of(p.t_start))
                             for g in self.groups.values() if g.stream.started})
        return passage_record(fields, axles, accel, health, notes, list(p.observations))
