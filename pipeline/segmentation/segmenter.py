"""The streaming segmenter: trigger, axles, wheel windows and passage records.

Data flow, decided per internal block (see :mod:`pipeline.segmentation.stream`) but
computed on runs of consecutive blocks at once:

* every group: block statistics into a :class:`BlockHistory` (baseline fits, health);
* foot group, quiet track: the trigger compares the ``trigger_rank``-largest foot strain
  (block maxima) with the idle baseline of the block's epoch; on a trigger the passage's
  unloaded reference is fixed by a line fit to the quiet blocks before the passage start,
  and the pulse finder replays the pre-trigger margin from the ring buffer;
* foot group, inside a passage: wheel pulses -> :class:`AxleTracker` -> axles; each
  completed axle plans two wheel windows; in a long passage the foot reference is refitted
  in the gaps between axles (the rest of the run is then looked at again with it); the
  passage ends after quiet track long enough for the train's speed (``end_gap_m / v``),
  or at the ``max_passage_s`` cap;
* at every progress step (``progress_s`` on the foot's absolute sample grid) of an open
  passage: the axles complete by then and a bound on the middle time of every axle still
  to come (:mod:`pipeline.segmentation.progress`);
* after every run of any group: each group cuts its part of the windows it has processed,
  complete windows are published in order, then the progress events of the steps every
  group has processed (counting only axles whose windows end before the step), and a
  closed passage's record follows its last window and step.  A group is processed once
  ``process_s`` of new data is in, or earlier when something is due: in a passage the
  foot every 2.5 m of travel and when an axle may complete, every group at the end of a
  window waiting for its part.

Nothing depends on how the samples were split into ``feed`` calls (nor on when a group
was processed): each feed's events are returned sorted by their time (trigger, window
end, progress step, passage end).
"""

from __future__ import annotations

import bisect
import math
import sys
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from pipeline.segmentation.axles import AxlePass, AxleTracker
from pipeline.segmentation.baseline import (BlockHistory, BlockStats, ReferenceLine, block_stats,
                                            refit_reference)
from pipeline.segmentation.health import OK, STATUS_NAMES, HealthSoFar, grating_status
from pipeline.segmentation.params import SegmentationParams, parse_train
from pipeline.segmentation.progress import EntryGratings, ProgressStep, entry_gratings, least_travel_s
from pipeline.segmentation.pulses import PulseFinder, PulseSpan, pulse_centroids
from pipeline.segmentation.records import (axle_records, direction_of, grating_health, passage_record,
                                           sensor_health, wheel_window)
from pipeline.segmentation.stream import GroupStream, Run
from pipeline.segmentation.windows import GroupPart, WindowPlan, sample_range, strain_of, window_span
from schemas.keys import passage_id as make_passage_id
from schemas.layout import Layout
from schemas.messages import PassageProgress, PassageRecord, PassageStarted, SensorHealth, WheelWindow

Event = PassageStarted | WheelWindow | PassageProgress | PassageRecord
_GROUP_COUNTERS = ("batches", "samples", "late_batches", "duplicate_batches", "duplicate_samples",
                   "overlapping_batches", "gaps", "gap_samples", "lost_samples", "clock_jumps",
                   "restarts", "nan_samples")
_AXLE_LOOK_M = 2.5  # an open passage's foot data is looked at at least every this much travel
_COUNTERS = ("malformed_batches", "passages", "passages_capped", "passages_without_axles",
             "axles", "axles_split_pulses", "windows", "windows_clipped", "windows_forced",
             "dropped_pulse_clusters")


class _Group:
    """Static facts and live state of one sampling group."""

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
        self.counter = {c: f"{name}.{c}" for c in _GROUP_COUNTERS}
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


@dataclass
class _Passage:
    """An open (or closing) passage."""

    key: int
    pid: str
    t_start: float
    t_trigger: float
    trigger_index: int
    exclude: list[tuple[float, float]]
    tracker: AxleTracker
    foot_reference: ReferenceLine
    foot_enabled: np.ndarray
    start_status: dict[str, np.ndarray] = field(default_factory=dict)  # status codes (see .health)
    references: dict[str, ReferenceLine] = field(default_factory=dict)
    # (group, rail) -> the columns (and their ids) of that rail's windows
    window_columns: dict[tuple[str, str], tuple[np.ndarray, list[str]]] = field(default_factory=dict)
    next_check: float | None = None
    axles: list[AxlePass] = field(default_factory=list)  # times: seconds since the trigger
    axle_times: list[float] = field(default_factory=list)  # when each axle passed the middle
    window_ends: list[int] = field(default_factory=list)  # last foot sample of each axle's windows
    quiet_s: float = 0.0
    last_active: float = 0.0
    foot_lost: np.ndarray | None = None
    foot_samples: int = 0
    foot_ptp: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)
    counters_at_start: dict[str, int] = field(default_factory=dict)
    t_end: float | None = None
    open_windows: int = 0
    last_window_end: float = -np.inf
    braking: tuple[int, float] = (0, 0.0)  # (axles seen, deceleration estimate m/s2)
    # consecutive axles far enough apart for an unloaded stretch of some grating between them
    quiet_gaps: list[tuple[AxlePass, AxlePass]] = field(default_factory=list)
    # reference refits: (newest quiet foot data, s since the trigger; gaps known then)
    refits: list[tuple[float, int]] = field(default_factory=list)
    group_references: dict[tuple[str, int], ReferenceLine] = field(default_factory=dict)
    reference_index: float = 0.0  # foot sample index of the reference's newest quiet data
    reference_moved: bool = False
    # progress: entry gratings and the bound set by lost entry data, per travel direction
    entry: dict[int, EntryGratings] = field(default_factory=dict)
    blind_bound: dict[int, float] = field(default_factory=lambda: {1: np.inf, -1: np.inf})
    open_steps: int = 0
    last_step_t: float = -np.inf
    windows_out: int = 0
    windows_ended: int = 0  # leading axles whose windows end before the latest step
    t_known: float = -np.inf
    health: list[SensorHealth] = field(default_factory=list)
    health_state: list[tuple[str, str]] = field(default_factory=list)  # (id, status) of ``health``
    health_tally: dict[str, HealthSoFar] = field(default_factory=dict)
    last_progress: tuple | None = None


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
                 train: dict | None = None):
        self.layout = layout
        self.params = params if params is not None else SegmentationParams()
        self.train = parse_train(train)
        self._counters: Counter = Counter()
        self._layout_id = layout.layout_id()
        self._groups = {g.name: _Group(layout, g.name, self.params, self._counters)
                        for g in layout.groups}
        feet = [g for g in self._groups.values() if g.is_foot.any()]
        if len(feet) != 1:
            raise ValueError(f"layout {layout.site!r}: the foot gratings must form exactly one "
                             f"sampling group, found them in {[g.name for g in feet]}")
        self._foot = feet[0]
        self._others = [g for g in self._groups.values() if g is not self._foot]
        foot = self._foot
        self._foot_usable = foot.is_foot & ~foot.faulty
        self._foot_scale = 1000.0 / foot.k
        x_foot = foot.x[foot.is_foot]
        self._x_span = (float(x_foot.min()), float(x_foot.max()))
        self._x_mid = 0.5 * (self._x_span[0] + self._x_span[1])
        self._half_span = 0.5 * (self._x_span[1] - self._x_span[0])
        p = self.params
        # the trigger's idle baseline is fixed per epoch of this many blocks
        self._epoch_blocks = max(1, round(0.5 / foot.block_s))
        self._epoch_ref: tuple[int, np.ndarray | None] = (-1, None)
        self._pulses = PulseFinder(len(foot.ids), p.pulse_on_ue, p.pulse_off_ue, p.pulse_min_samples)
        self._passage: _Passage | None = None
        self._closing: list[_Passage] = []
        self._closed_intervals: list[tuple[float, float]] = []  # excluded from baseline fits
        self._idle_exclusions: list[tuple[float, float]] = []  # ... and from the idle baseline
        self._windows: list[WindowPlan] = []
        self._progress: list[ProgressStep] = []
        step_blocks = max(1, round(p.progress_s / foot.block_s))
        self._progress_len = step_blocks * foot.block_len
        self._health_len = max(1, round(p.progress_health_s / (step_blocks * foot.block_s))) * self._progress_len
        self._max_steps = math.ceil(2 * p.ring_s / (step_blocks * foot.block_s))
        self._max_speed = p.max_speed_kmh / 3.6
        self._speed_factor = 1 + p.speed_margin  # an unseen axle's speed over its train's last one
        # an ended pulse is seen up to one detection sample late
        self._slack_m = self._max_speed * foot.step / foot.rate
        self._n_passages = 0
        self._sequence = 0
        for name in self._groups:
            for c in _GROUP_COUNTERS:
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
        events += self._emit_ready(force=True)
        return self._sorted(events)

    # ------------------------------------------------------------------ input checks
    def _checked(self, g: _Group, first: int, t0_s: float, wavelengths_nm) -> np.ndarray:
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

    def _event(self, key_s: float, event: Event) -> tuple[float, int, Event]:
        self._sequence += 1
        return (key_s, self._sequence, event)

    @staticmethod
    def _sorted(events: list[tuple[float, int, Event]]) -> list[Event]:
        return [e for _, _, e in sorted(events, key=lambda item: (item[0], item[1]))]

    # ------------------------------------------------------------------ runs of blocks
    def _drain(self, g: _Group, final: bool) -> list[tuple[float, int, Event]]:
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
            events += self._emit_ready(force=False)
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
        for plan in self._windows:
            for g in self._groups.values():
                if g.name not in plan.parts and g.stream.started:
                    last = plan.foot_range[1] if g is foot else g.stream.index_of(plan.t_hi_s)
                    g.due = min(g.due, g.block_end(last + 1))

    def _restart(self, g: _Group) -> list[tuple[float, int, Event]]:
        self._counters[f"{g.name}.restarts"] += 1
        events = self._drain(g, final=True)
        if g is self._foot and self._passage is not None:
            events += self._close(self._passage.last_active, "stream restarted (sample index jump)")
        g.stream.reset()
        return events

    def _rank_largest(self, strain_ue: np.ndarray, columns: np.ndarray) -> np.ndarray:
        """The ``trigger_rank``-largest value of each row over ``columns`` (-inf for NaN)."""
        vals = strain_ue[:, columns]
        vals[np.isnan(vals)] = -np.inf
        # the rank is small: taking out the largest value rank - 1 times beats a partition
        rows = np.arange(vals.shape[0])
        for _ in range(min(self.params.trigger_rank, vals.shape[1]) - 1):
            vals[rows, vals.argmax(axis=1)] = -np.inf
        return vals.max(axis=1)

    def _idle_reference(self, epoch: int) -> np.ndarray | None:
        """Trigger baseline of one epoch (the last one found when no quiet block is left)."""
        if self._epoch_ref[0] != epoch:
            foot = self._foot
            t_epoch = foot.stream.time_of(epoch * self._epoch_blocks * foot.block_len)
            ref = foot.history.idle_reference(t_epoch, self.params.pre_trigger_s,
                                              self.params.baseline_tau_s, self._idle_exclusions)
            self._epoch_ref = (epoch, ref if ref is not None else self._epoch_ref[1])
        return self._epoch_ref[1]

    def _find_trigger(self, run: Run, stats: BlockStats, pos: int) -> int | None:
        """First block (offset in the run, >= pos) whose activity reaches ``trigger_on_ue``."""
        bl = self._foot.block_len
        first_block = run.start_index // bl
        n_blocks = stats.maximum.shape[0]
        k = pos
        while k < n_blocks:
            epoch = (first_block + k) // self._epoch_blocks
            stop = min(n_blocks, (epoch + 1) * self._epoch_blocks - first_block)
            ref = self._idle_reference(epoch)
            if ref is not None:
                strain_max = (stats.maximum[k:stop] - ref) * self._foot_scale
                hit = np.flatnonzero(self._rank_largest(strain_max, self._foot_usable)
                                     >= self.params.trigger_on_ue)
                if hit.size:
                    return k + int(hit[0])
            k = stop
        return None

    def _foot_run(self, run: Run, stats: BlockStats) -> list[tuple[float, int, Event]]:
        foot = self._foot
        bl = foot.block_len
        n_blocks = stats.maximum.shape[0]
        events: list[tuple[float, int, Event]] = []
        pos = 0
        while pos < n_blocks:
            if self._passage is None:
                hit = self._find_trigger(run, stats, pos)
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
        exclude = list(self._closed_intervals)
        status = self._start_status(foot, t_start)
        tracker = AxleTracker(self._x_span[0], self._x_span[1], prm.min_axle_gratings,
                              prm.axle_split_m, prm.pulse_dip_m, prm.finalize_m, prm.min_speed_kmh / 3.6,
                              self._max_speed, self._slack_m, foot.rails)
        reference = foot.history.reference(t_start, prm.baseline_fit_s, exclude)
        idle = self._epoch_ref[1]
        unknown = np.isnan(reference.level_nm) & ~np.isnan(idle)
        if unknown.any():  # no quiet track before this passage: hold the trigger's baseline
            reference = ReferenceLine(np.where(unknown, idle, reference.level_nm),
                                      reference.slope_nm_per_sample, reference.index_ref)
        p = _Passage(key=self._n_passages, pid=pid, t_start=t_start, t_trigger=t_trigger,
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
        self._passage = p
        self._pulses.reset()
        return [self._event(t_trigger, PassageStarted(passage_id=pid, site=self.layout.site,
                                                      layout_id=self._layout_id, t_start_s=t_start))]

    def _passage_replay_start(self) -> int:
        """First block of the pre-trigger margin, which the pulse finder replays."""
        foot = self._foot
        lo = math.floor(foot.stream.index_of(self._passage.t_start))
        return max(lo - lo % foot.block_len, foot.stream.received_end - foot.stream.ring_len)

    def _start_status(self, g: _Group, t_start: float) -> np.ndarray:
        """Grating status from the quiet track before a passage start."""
        lo = t_start - self.params.baseline_fit_s
        return grating_status(g.history.lost_fraction(lo, t_start), g.history.max_ptp(lo, t_start),
                              g.faulty, self.params.dead_lost_fraction, self.params.stuck_pm * 1e-3)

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
        block_start = start + bl * np.arange(n_blocks)
        t_first = s.times_of(block_start)
        t_next = s.times_of(block_start + bl)
        ref = p.foot_reference
        ref_a = ref.at(block_start)
        ref_b = ref.at(block_start + bl)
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
        finder_state = self._pulses.snapshot()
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
        active = self._rank_largest((stats.maximum - ref_a) * self._foot_scale, p.foot_enabled)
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
        quiet_l = (active < prm.trigger_off_ue).tolist()
        all_lost_l, block_start_l = all_lost.tolist(), block_start.tolist()
        rel_next_l = ((block_start + bl - p.trigger_index) / foot.rate).tolist()
        # blocks that lost most samples of both rails' entry gratings, per travel direction
        mostly_lost = 2 * stats.lost > n_detect
        blind = {d: mostly_lost[:, e.columns].all(axis=1) for d, e in p.entry.items()}
        blind_l = (blind[1] | blind[-1]).tolist()
        step_l = (((block_start + bl) % self._progress_len == 0) & (block_start + bl > p.trigger_index)).tolist()
        # progress steps in plain floats, from facts that change only with the axles and
        # the lost-data bounds (see _step_facts)
        facts = None
        n_steps = 0
        max_speed, factor, accel, health_len = (self._max_speed, self._speed_factor, prm.max_accel_mps2,
                                                self._health_len)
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
                self._blind(p, block_start_l[k], [d for d in (1, -1) if blind[d][k]])
                facts = None
            if step_l[k]:
                if facts is None or facts[0] != len(p.axles):
                    facts = self._step_facts(p)
                n_axles, v_last, t_last, distance, blind_bound = facts
                speed = max_speed if v_last is None else min(max_speed, factor * v_last
                                                             + accel * max(rel_now - t_last, 0.0))
                unseen = rel_now + least_travel_s(distance, speed, accel, max_speed)
                index = block_start_l[k] + bl
                self._progress.append(ProgressStep(p.key, index, t_now, n_axles,
                                                   min(unseen, p.tracker.earliest_middle_s(), blind_bound),
                                                   index % health_len == 0))
                n_steps += 1
                p.last_step_t = t_now
            if after_trigger_l[k]:
                if p.quiet_s >= prm.quiet_min_s and p.quiet_s >= self._quiet_needed(p, rel_now):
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
        p.open_steps += n_steps
        counted = (t_first >= p.t_start) & (np.arange(n_blocks) <= k)
        p.foot_lost += stats.lost[counted].sum(axis=0)
        p.foot_samples += int(counted.sum()) * n_detect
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
            self._pulses.restore(finder_state)
            done = k + 1
            self._pulses.run(start // step, n_detect, strain_lo[:done], strain_hi[:done],
                             stats.lost[:done], p.foot_enabled, cell_strain)
        return stop_at, events

    # ------------------------------------------------------------------ progress
    def _blind(self, p: _Passage, index: int, directions: list[int]) -> None:
        """A block from foot sample ``index`` on hid the entry gratings of ``directions``:
        an axle crossing them then reaches the middle no sooner than at the top speed."""
        rel = (index - p.trigger_index) / self._foot.rate
        for d in directions:
            p.blind_bound[d] = min(p.blind_bound[d],
                                   rel + (p.entry[d].distance_m - self._slack_m) / self._max_speed)

    def _step_facts(self, p: _Passage) -> tuple[int, float | None, float, float, float]:
        """What a progress step's bound takes from the axles found so far (see :mod:`.progress`).

        Returns the axles completed, the last one's speed (m/s; None before the first axle:
        then any speed up to the top one) and middle time (s since the trigger), the least
        distance an unseen axle still has to the middle (m) and the lost-data bound (s since
        the trigger), both for the train's direction (before the first axle: either)."""
        prm = self.params
        if p.axles:
            direction = 1 if p.axles[0].velocity_mps > 0 else -1
            last = p.axles[-1]
            v_last, t_last = abs(last.velocity_mps), last.t_mid_s
            entry, blind = p.entry[direction].distance_m, p.blind_bound[direction]
        else:
            v_last, t_last = None, 0.0
            entry = min(p.entry[1].distance_m, p.entry[-1].distance_m)
            blind = min(p.blind_bound[1], p.blind_bound[-1])
        return len(p.axles), v_last, t_last, entry - prm.pulse_lag_m - self._slack_m, blind

    def _progress_events(self, p: _Passage, steps: list[ProgressStep]) -> list[tuple[float, PassageProgress]]:
        """The progress events (and their times) of consecutive steps of passage ``p`` whose
        data every group has processed; a step with no news has none.

        Counts only axles whose windows are out; ``t_known_s`` never goes back."""
        p.open_steps -= len(steps)
        foot = self._foot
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
                    passage_id=p.pid, site=self.layout.site, layout_id=self._layout_id, t_known_s=known,
                    axles_published=n_published, direction=state[2], sensor_health=list(p.health))))
        return out

    def _health_so_far(self, p: _Passage, t_s: float) -> list[SensorHealth]:
        """Gratings judged unusable from the passage start to ``t_s``, by the record's rule."""
        prm = self.params
        bad = []
        for g in self._groups.values():
            if not g.stream.started:
                continue
            if g.name not in p.health_tally:
                p.health_tally[g.name] = HealthSoFar(len(g.ids), p.t_start)
            tally = p.health_tally[g.name]
            tally.extend(g.history, t_s)
            status, lost = grating_health(tally.lost_fraction(g.history.block_len), tally.max_ptp(), g.faulty,
                                          self._group_state(p, g)[1], prm.dead_lost_fraction,
                                          prm.stuck_pm * 1e-3)
            bad += [SensorHealth(sensor_id=g.ids[i], status=STATUS_NAMES[status[i]], lost_fraction=float(lost[i]))
                    for i in np.flatnonzero(status).tolist()]
        return bad

    def _quiet_needed(self, p: _Passage, t_now: float) -> float:
        """Quiet track that ends the passage: ``end_gap_m`` at the predicted speed, s.

        ``t_now`` is on the axles' clock: seconds since the trigger."""
        prm = self.params
        if not p.axles:
            return prm.quiet_min_s
        if p.braking[0] != len(p.axles):
            recent = p.axles[-8:]
            t = np.array([a.t_mid_s for a in recent])
            v = np.abs([a.velocity_mps for a in recent])
            accel = float(np.polyfit(t - t[-1], v, 1)[0]) if len(recent) >= 2 and np.ptp(t) > 0 else 0.0
            p.braking = (len(p.axles), min(accel, 0.0))
        last = p.axles[-1]
        # a braking train may be about to stop on the array: extrapolate its speed
        speed = abs(last.velocity_mps) + p.braking[1] * (t_now - last.t_mid_s)
        if speed <= prm.min_speed_kmh / 3.6:
            return prm.quiet_max_s
        return min(max(prm.end_gap_m / speed, prm.quiet_min_s), prm.quiet_max_s)

    def _add_axle(self, p: _Passage, axle: AxlePass) -> None:
        prm = self.params
        if p.axles and np.sign(axle.velocity_mps) != np.sign(p.axles[0].velocity_mps):
            p.notes.append(f"axle {len(p.axles) + 1} moved against the train's direction")
        p.axles.append(axle)
        self._counters["axles"] += 1
        index = len(p.axles)
        self._refit_foot_reference(p)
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
            self._windows.append(WindowPlan(
                passage_key=p.key, axle_index=index, side=side,
                rail=self.layout.side_rail(side, direction), t_center_s=t_mid,
                speed_kmh=abs(axle.velocity_mps) * 3.6, t_lo_s=t_lo, t_hi_s=t_hi,
                foot_range=foot_range, foot_reference=p.foot_reference, refits=len(p.refits)))
            p.open_windows += 1
        p.last_window_end = max(p.last_window_end, t_hi)

    def _gap_span(self, prev: AxlePass, new: AxlePass, x_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """When each grating at ``x_m`` (shape (m,)) is unloaded between two axles.

        From when ``prev`` is ``anchor_clear_m`` past the grating until ``new`` is that
        far before it, in seconds since the trigger, shapes (m,).
        """
        dx = x_m - self._x_mid
        clear = self.params.anchor_clear_m
        lo = prev.t_mid_s + (dx + math.copysign(clear, prev.velocity_mps)) / prev.velocity_mps
        hi = new.t_mid_s + (dx - math.copysign(clear, new.velocity_mps)) / new.velocity_mps
        return lo, hi

    def _refit_foot_reference(self, p: _Passage) -> None:
        """Refit the foot reference after the gap between the last two axles.

        Each grating is unloaded from when the earlier axle is ``anchor_clear_m`` past it
        until the later one is that far before it (a car's bogie gap, a wagon's middle);
        once the reference's newest quiet data is ``refit_age_s`` old, it is refitted
        (:meth:`_refitted`).
        """
        if len(p.axles) < 2:
            return
        prev, new = p.axles[-2], p.axles[-1]
        if np.sign(prev.velocity_mps) != np.sign(new.velocity_mps):
            return
        foot = self._foot
        lo, hi = self._gap_span(prev, new, foot.x)
        if not ((hi - lo) * foot.rate >= foot.block_len).any():
            return
        p.quiet_gaps.append((prev, new))
        anchor = p.trigger_index + float(hi.max()) * foot.rate
        if anchor - p.reference_index < self.params.refit_age_s * foot.rate:
            return
        p.reference_index = anchor
        p.refits.append((float(hi.max()), len(p.quiet_gaps)))
        p.foot_reference = self._refitted(p, foot, p.foot_reference, len(p.refits) - 1)
        p.reference_moved = True

    def _refitted(self, p: _Passage, g: _Group, base: ReferenceLine, refit: int) -> ReferenceLine:
        """Reference of group ``g`` refitted as refit number ``refit`` of the passage says.

        The line is fitted to the unloaded blocks of each grating in the ``baseline_fit_s``
        before the refit's newest quiet data (and the quiet track before the passage start
        when that is as recent).  Foot blocks are placed by sample index, the other groups'
        by time (their clocks meet the foot's only there).
        """
        prm = self.params
        foot = self._foot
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
        at_lo, at_hi = block_pos[rows] - half_block, block_pos[rows] + half_block
        before = h.in_interval(p.t_start - prm.baseline_fit_s, p.t_start, p.exclude)[rows]
        quiet = np.repeat(before[:, None], len(g.ids), axis=1)
        for prev, new in p.quiet_gaps[:n_gaps]:
            lo, hi = self._gap_span(prev, new, g.x)
            lo, hi = position(lo), position(hi)
            if hi.max() >= fit_from:
                # only blocks inside the gap's widest span can be quiet for some grating
                inside = np.flatnonzero((at_lo >= lo.min()) & (at_hi <= hi.max()))
                quiet[inside] |= (at_lo[inside, None] >= lo) & (at_hi[inside, None] <= hi)
        # blocks unloaded for no grating add only zeros to the fit's sums: left out
        used = np.flatnonzero(quiet.any(axis=1))
        return refit_reference(base, h.index_mid[rows[used]], h.mean[rows[used]], quiet[used],
                               0.25 * prm.baseline_fit_s * g.rate)

    def _group_reference(self, p: _Passage, g: _Group, refits: int) -> ReferenceLine:
        """Reference of a non-foot group after the first ``refits`` refits, cached."""
        key = (g.name, refits)
        if key not in p.group_references:
            p.group_references[key] = (self._group_state(p, g)[0] if refits == 0 else
                                       self._refitted(p, g, self._group_reference(p, g, refits - 1),
                                                      refits - 1))
        return p.group_references[key]

    def _close(self, last_active: float, reason: str | None,
               capped: bool = False) -> list[tuple[float, int, Event]]:
        p = self._passage
        axles, _ = p.tracker.update(np.inf, final=True)
        for axle in axles:
            self._add_axle(p, axle)
        self._counters["dropped_pulse_clusters"] += p.tracker.dropped_clusters
        self._counters["axles_split_pulses"] += len(p.tracker.split_pulses)
        for k, (count, farthest) in sorted(p.tracker.split_pulses.items()):
            p.notes.append(f"axle {k}: {count} pulses up to {farthest:.2f} m from it (closer than "
                           f"axle_split_m {self.params.axle_split_m:g} m) taken as its own split pulses, "
                           f"not a new axle")
        if reason:
            p.notes.append(reason)
        if not p.axles:
            self._counters["passages_without_axles"] += 1
        p.t_end = max(last_active, p.t_trigger) + self.params.post_margin_s
        horizon = p.t_start - self.params.ring_s - self.params.baseline_fit_s
        self._closed_intervals = [iv for iv in self._closed_intervals if iv[1] >= horizon]
        # after a capped passage the old level is gone: later fits start after it
        self._closed_intervals.append((-np.inf if capped else p.t_start, p.t_end))
        self._idle_exclusions = [iv for iv in self._idle_exclusions if iv[1] >= horizon]
        if capped:
            # the level that held the passage open becomes the new unloaded reading at once
            t_close = last_active
            self._idle_exclusions.append((-np.inf, t_close))
            relearned = self._foot.history.idle_reference(t_close, 0.0, 0.2, [])
            self._epoch_ref = (-1, relearned if relearned is not None else self._epoch_ref[1])
        else:
            self._idle_exclusions.append((p.t_start, p.t_end))
            self._epoch_ref = (-1, self._epoch_ref[1])
        self._closing.append(p)
        self._passage = None
        self._pulses.reset()
        return self._emit_ready(force=False)

    # ------------------------------------------------------------------ output
    def _passage_by_key(self, key: int) -> _Passage:
        if self._passage is not None and self._passage.key == key:
            return self._passage
        return next(q for q in self._closing if q.key == key)

    def _group_state(self, p: _Passage, g: _Group) -> tuple[ReferenceLine, np.ndarray]:
        """Reference line and status of a group for a passage, fixed at first use."""
        if g.name not in p.references:
            p.references[g.name] = (p.foot_reference if g is self._foot else
                                    g.history.reference(p.t_start, self.params.baseline_fit_s, p.exclude))
            if g.name not in p.start_status:
                p.start_status[g.name] = self._start_status(g, p.t_start)
        return p.references[g.name], p.start_status[g.name]

    def _cut(self, plan: WindowPlan, g: _Group) -> GroupPart:
        p = self._passage_by_key(plan.passage_key)
        s = g.stream
        if not s.started:
            return GroupPart(0, plan.t_lo_s, [], np.empty((0, 0)))
        reference, status = self._group_state(p, g)
        if (g.name, plan.rail) not in p.window_columns:  # the status is fixed for the passage
            columns = np.flatnonzero((g.rails == plan.rail) & (status == OK))
            p.window_columns[g.name, plan.rail] = columns, [g.ids[c] for c in columns]
        columns, ids = p.window_columns[g.name, plan.rail]
        if g is self._foot:
            reference = plan.foot_reference
            lo, hi = plan.foot_range
        else:
            reference = self._group_reference(p, g, plan.refits)
            lo, hi = sample_range(plan.t_lo_s, plan.t_hi_s, s.index_of)
        values = s.read(lo, hi + 1, columns)
        return GroupPart(lo, s.time_of(lo), list(ids),
                         strain_of(values, np.arange(lo, hi + 1), reference, columns, g.k))

    def _emit_ready(self, force: bool) -> list[tuple[float, int, Event]]:
        events: list[tuple[float, int, Event]] = []
        overflow = len(self._windows) - self.params.max_pending_windows
        # every group cuts its part of every window it has processed, not only of the
        # first one waiting: a group that runs ahead must not overwrite its ring first
        for g in self._groups.values():
            for i, plan in enumerate(self._windows):
                if g.name in plan.parts:
                    continue
                done = (g.stream.started and plan.foot_range[1] < g.stream.next_block if g is self._foot
                        else g.processed_past(plan.t_hi_s))
                if not (done or force or i < overflow):
                    break
                plan.forced |= not (done or force)
                plan.parts[g.name] = self._cut(plan, g)
        while self._windows and len(self._windows[0].parts) == len(self._groups):
            plan = self._windows.pop(0)
            if plan.forced:
                self._counters["windows_forced"] += 1
                self._passage_by_key(plan.passage_key).notes.append(
                    f"axle {plan.axle_index} {plan.side}: window published before every group "
                    f"had delivered its data")
            events.append(self._event(plan.t_hi_s, self._window(plan)))
        ready = self._ready_steps(force)
        while ready:  # the ready steps, passage by passage
            key = self._progress[0].passage_key
            n = next((i for i, step in enumerate(self._progress[:ready]) if step.passage_key != key), ready)
            steps = self._progress[:n]
            del self._progress[:n]
            ready -= n
            events += [self._event(t, e) for t, e in self._progress_events(self._passage_by_key(key), steps)]
        while self._closing:
            p = self._closing[0]
            if p.open_windows or p.open_steps or not (
                    force or all(g.processed_past(p.t_end) for g in self._groups.values())):
                break
            self._closing.pop(0)
            events.append(self._event(max(p.t_end, p.last_window_end, p.last_step_t), self._record(p)))
        return events

    def _ready_steps(self, force: bool) -> int:
        """How many queued progress steps every group has processed (all when ``force``; a
        group that stopped delivering holds steps back for at most twice the ring)."""
        steps = self._progress
        foot = self._foot.stream

        def waiting(step: ProgressStep) -> bool:
            return not (foot.started and step.index <= foot.next_block
                        and all(g.processed_past(step.t_s) for g in self._others))

        forced = len(steps) if force else max(0, len(steps) - self._max_steps)
        if all(g.stream.linear_clock for g in self._groups.values()):
            # steps come in stream order: once one waits, every later one does
            return bisect.bisect_left(steps, True, lo=forced, key=waiting)
        return next((i for i in range(forced, len(steps)) if waiting(steps[i])), len(steps))

    def _window(self, plan: WindowPlan) -> WheelWindow:
        p = self._passage_by_key(plan.passage_key)
        p.open_windows -= 1
        p.windows_out += 1
        self._counters["windows"] += 1
        fields = dict(passage_id=p.pid, site=self.layout.site, layout_id=self._layout_id,
                      axle_index=plan.axle_index, side=plan.side, rail=plan.rail,
                      direction=direction_of(p.axles), t_center_s=plan.t_center_s,
                      speed_kmh=plan.speed_kmh,
                      wheel_diameter_m=self.train.wheel_diameter_m if self.train else None)
        parts = {name: plan.parts[name] for name in self._groups}
        return wheel_window(fields, parts, {name: g.rate for name, g in self._groups.items()})

    def _record(self, p: _Passage) -> PassageRecord:
        prm = self.params
        notes = list(p.notes)
        health = []
        for g in self._groups.values():
            if g is self._foot and p.foot_samples:
                lost = p.foot_lost / p.foot_samples
                ptp = np.where(np.isfinite(p.foot_ptp), p.foot_ptp, np.nan)
            else:
                lost = g.history.lost_fraction(p.t_start, p.t_end)
                ptp = g.history.max_ptp(p.t_start, p.t_end)
            group_health, group_notes = sensor_health(g.ids, lost, ptp, g.faulty, p.start_status.get(g.name),
                                                      prm.dead_lost_fraction, prm.stuck_pm * 1e-3)
            health += group_health
            notes += group_notes
        for name in self._groups:
            for what in ("gaps", "clock_jumps", "late_batches", "duplicate_batches"):
                key = f"{name}.{what}"
                delta = self._counters[key] - p.counters_at_start.get(key, 0)
                if delta:
                    notes.append(f"{name}: {delta} {what.replace('_', ' ')} during the passage")
        if p.foot_samples:
            lost = p.foot_lost[self._foot_usable].sum() / (p.foot_samples * self._foot_usable.sum())
            if lost > prm.degraded_lost_fraction:
                notes.append(f"lost peaks: {100 * lost:.1f} % of foot samples")
        axles, accel = axle_records(p.axles, p.axle_times, prm.bogie_tolerance,
                                    self.train.axles_per_vehicle if self.train else None)
        fields = dict(passage_id=p.pid, site=self.layout.site, layout_id=self._layout_id,
                      t_start_s=p.t_start, t_end_s=p.t_end, direction=direction_of(p.axles),
                      train_id=self.train.train_id if self.train else None)
        return passage_record(fields, axles, accel, health, notes)
