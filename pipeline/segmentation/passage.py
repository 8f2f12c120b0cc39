"""The state of one passage while it is open (and closing): axles, references, progress.

The passage loop of :class:`~pipeline.segmentation.Segmenter` fills it; the publisher
(:mod:`.publish`) cuts its windows and records from it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.segmentation.axles import AxlePass, AxleTracker
from pipeline.segmentation.baseline import ReferenceLine
from pipeline.segmentation.groups import SamplingGroup
from pipeline.segmentation.health import HealthSoFar
from pipeline.segmentation.params import SegmentationParams
from pipeline.segmentation.progress import EntryGratings
from pipeline.segmentation.windows import ColumnConversion
from schemas.messages import SensorHealth


@dataclass
class Passage:
    """An open (or closing) passage: what the segmenter has found and still owes for it."""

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
    # group -> the columns in the windows of both rails, and where each rail's are among
    # them (and their ids)
    window_columns: dict[str, tuple[np.ndarray, dict[str, tuple[slice | np.ndarray, list[str]]]]] = field(
        default_factory=dict)
    # group -> the conversion of those columns against the latest reference used
    conversions: dict[str, ColumnConversion] = field(default_factory=dict)
    next_check: float | None = None
    axles: list[AxlePass] = field(default_factory=list)  # times: seconds since the trigger
    axle_times: list[float] = field(default_factory=list)  # when each axle passed the middle
    window_ends: list[int] = field(default_factory=list)  # last foot sample of each axle's windows
    quiet_s: float = 0.0
    last_active: float = 0.0
    foot_lost: np.ndarray | None = None
    foot_samples: int = 0
    foot_ptp: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)  # what went wrong: the record's `degraded`
    observations: list[str] = field(default_factory=list)  # train facts, not faults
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

    def group_state(self, g: SamplingGroup, foot: SamplingGroup,
                    prm: SegmentationParams) -> tuple[ReferenceLine, np.ndarray]:
        """Reference line and status codes of group ``g`` for this passage, fixed at first use."""
        if g.name not in self.references:
            self.references[g.name] = (self.foot_reference if g is foot else
                                       g.history.reference(self.t_start, prm.baseline_fit_s, self.exclude))
            if g.name not in self.start_status:
                self.start_status[g.name] = g.status_before(self.t_start, prm)
        return self.references[g.name], self.start_status[g.name]

    def step_facts(self, lag_m: float, slack_m: float) -> tuple[int, float | None, float, float, float]:
        """What a progress step's bound takes from the axles found so far (see :mod:`.progress`).

        Returns the axles completed, the last one's speed (m/s; None before the first axle:
        then any speed up to the top one) and middle time (s since the trigger), the least
        distance an unseen axle still has to the middle (m) and the lost-data bound (s since
        the trigger), both for the train's direction (before the first axle: either).
        ``lag_m`` + ``slack_m``: how far an axle may be past the entry grating before its
        pulse there is seen to end."""
        if self.axles:
            direction = 1 if self.axles[0].velocity_mps > 0 else -1
            last = self.axles[-1]
            v_last, t_last = abs(last.velocity_mps), last.t_mid_s
            entry, blind = self.entry[direction].distance_m, self.blind_bound[direction]
        else:
            v_last, t_last = None, 0.0
            entry = min(self.entry[1].distance_m, self.entry[-1].distance_m)
            blind = min(self.blind_bound[1], self.blind_bound[-1])
        return len(self.axles), v_last, t_last, entry - lag_m - slack_m, blind

    def blind(self, rel_s: float, directions: list[int], slack_m: float, max_speed_mps: float) -> None:
        """A block from ``rel_s`` (s since the trigger) on hid the entry gratings of
        ``directions``: an axle crossing them then reaches the middle no sooner than at the
        top speed (``slack_m``: how far past a grating a wheel may be when its pulse ends)."""
        for d in directions:
            self.blind_bound[d] = min(self.blind_bound[d],
                                     rel_s + (self.entry[d].distance_m - slack_m) / max_speed_mps)

    def quiet_needed(self, t_now: float, prm: SegmentationParams) -> float:
        """Quiet track that ends the passage: ``end_gap_m`` at the predicted speed, s.

        ``t_now`` is on the axles' clock: seconds since the trigger."""
        if not self.axles:
            return prm.quiet_min_s
        if self.braking[0] != len(self.axles):
            recent = self.axles[-8:]
            t = np.array([a.t_mid_s for a in recent])
            v = np.abs([a.velocity_mps for a in recent])
            accel = float(np.polyfit(t - t[-1], v, 1)[0]) if len(recent) >= 2 and np.ptp(t) > 0 else 0.0
            self.braking = (len(self.axles), min(accel, 0.0))
        last = self.axles[-1]
        # a braking train may be about to stop on the array: extrapolate its speed
        speed = abs(last.velocity_mps) + self.braking[1] * (t_now - last.t_mid_s)
        if speed <= prm.min_speed_kmh / 3.6:
            return prm.quiet_max_s
        return min(max(prm.end_gap_m / speed, prm.quiet_min_s), prm.quiet_max_s)
