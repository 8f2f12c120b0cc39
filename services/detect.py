"""Detector worker: per-wheel windows in, verdicts and alarms out, one MCAP file per passage.

A worker serves one or more sites (one layout each).  Several workers may serve the same
sites: every worker buffers every open passage (windows, and the raw frames of both groups
from the pre-trigger margin on, kept in a short ring buffer before the start), but only the
passage's *owner* (rendezvous hashing over the workers that claim it, services/workers.py)
writes the MCAP file, runs the detectors and publishes.  When the owner dies, another
claimant becomes owner and finishes the passage from its own buffers.  The recording index
message marks a passage done for everyone.  See docs/distributed.md.
"""

from __future__ import annotations

import json
import logging
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from pipeline.detect import DetectorConfig, EarlyVerdicts, PassageDetector, SiteState, detect_passage
from schemas import frames, keys
from schemas import recording as rec
from schemas.layout import Layout
from schemas.messages import (ConfigChange, PassageProgress, PassageRecord, PassageStarted,
                              TrainAnnouncement, WheelWindow, dumps)
from services.passage_file import PassageFile
from services.recorder import recover_unfinished
from services.runtime import SOFTWARE_VERSION, Counters, ThrottledLog
from services.transport import CounterPublisher, SampleQueue, instance_name, open_session
from services.workers import (ClaimBook, RawSpool, live_detect_instances,
                              recover_dead_spools, rendezvous_owner)

logger = logging.getLogger(__name__)

# Raw data kept before a passage start and written to its file: the segmentation learns the
# unloaded baseline from the quiet track before a train (10 s by default), so a replay
# needs that stretch to reproduce the windows exactly.
PRE_BUFFER_S = 15.0
RECORDED_BEFORE_START_S = 14.0
# Ownership is decided only on a claim set unchanged for this long (wall time): the other
# workers' claims reach every worker within milliseconds on one bus, so the decision is
# taken once, and a finished passage's "done" message overtakes the owner's claim going.
CLAIM_SETTLE_S = 0.5
# Ownership also waits until every detector worker that was alive when this worker took the
# passage start has claimed it (or died), up to this long: under backpressure a worker's
# claim reaches the others as late as its receive thread is behind, and deciding without it
# would let two workers each own the passage.
CLAIM_WAIT_S = 30.0
# A finished passage's claim outlives it this long, so that the others have read the
# recording index (and stopped buffering) before the claim set changes under them.
CLAIM_LINGER_S = 10.0
# A buffered passage whose owner neither finished it nor died is dropped after this long.
DONE_GRACE_S = 60.0
# Finished passages whose results are published again when the API's subscription comes
# back (an API restart loses what was published while it was down); the store upserts.
REPUBLISHED_PASSAGES = 256
# Attachment of results published again: the other workers ignore replayed passage records.
REPLAY_ATTACHMENT = b"trackside-replay"
# Passage keys remembered as done, so late messages of a finished passage are not errors.
REMEMBERED_DONE = 1024
META_INCOMPLETE = "trackside.incomplete"
HOUSEKEEPING_S = 0.2
# Spooled raw batches copied into an owner's file per message handled (~70 us each): the
# 14 s margin is in the file within ~1 s of ownership, a message waits at most ~1 ms for it.
RAW_COPIED_PER_TURN = 16
# Messages queued between Zenoh and the worker, per site: 50 s of raw batches (~0.9 MB/s),
# so a stalled worker drops (and counts) instead of growing without bound.
QUEUE_PER_SITE = 5_000
# How long a restarted worker waits for the tokens of its dead namesake to vanish.
INSTANCE_RELEASE_S = 10.0
# Early-verdict latencies kept for the published percentiles.
LATENCY_SAMPLES = 2000
# Train describer announcements remembered per site, to match passages that start later.
REMEMBERED_ANNOUNCEMENTS = 64
# How long a starting worker waits for the API's answer with the site's detector configuration.
CONFIG_QUERY_TIMEOUT_S = 2.0
# Results are few and each one matters: wait for room rather than drop.
_RELIABLE = {"congestion_control": zenoh.CongestionControl.BLOCK}


@dataclass
class TrackedPassage:
    """One open passage as every claimant buffers it (bounded by ``max_passage_s``)."""

    started: PassageStarted
    pkey: str
    claim: zenoh.LivelinessToken | None  # None once handed to the lingering list
    opened_mono: float
    raw: RawSpool  # compact batches from the recorded margin on
    config: DetectorConfig  # in force when the passage started
    train: dict | None  # trackside.train/1 facts from the describer (or the worker's own)
    windows: list[WheelWindow] = field(default_factory=list)
    progress: list[PassageProgress] = field(default_factory=list)
    detector: PassageDetector | None = None  # only while this worker owns the passage
    early_fault: str | None = None  # the detector failed on the way: no more early verdicts
    record: PassageRecord | None = None
    recorder: PassageFile | None = None  # only while this worker owns the passage
    last_raw_ns: int = 0
    ended_mono: float | None = None
    holders: frozenset[str] = frozenset()  # claimants as last seen
    holders_since: float = 0.0  # time.monotonic() they were first seen so
    expected: frozenset[str] = frozenset()  # detector workers alive at the start, this one included


@dataclass
class SiteContext:
    """Everything a worker keeps for one site."""

    layout: Layout
    layout_id: int
    state_path: Path
    site_state: SiteState | None
    counters: Counters
    config: DetectorConfig
    config_change: ConfigChange | None = None  # the API's change in force, None = the worker's own
    announcements: deque = field(default_factory=lambda: deque(maxlen=REMEMBERED_ANNOUNCEMENTS))
    # Seconds from the receipt of the message that decided early verdicts to their publication.
    early_latency_s: deque = field(default_factory=lambda: deque(maxlen=LATENCY_SAMPLES))
    raw_ring: deque = field(default_factory=deque)  # (group, t0 ns, compact batch), PRE_BUFFER_S long
    passages: dict[str, TrackedPassage] = field(default_factory=dict)  # by passage key
    done: deque = field(default_factory=lambda: deque(maxlen=REMEMBERED_DONE))
    published: deque = field(default_factory=lambda: deque(maxlen=REPUBLISHED_PASSAGES))
    published_lock: threading.Lock = field(default_factory=threading.Lock)  # queryable reads it
    lingering: deque = field(default_factory=deque)  # (time.monotonic() to undeclare, claim token)
    listener_probe: zenoh.Publisher | None = None
    api_listening: bool = False
    metrics: CounterPublisher | None = None
    _state_text: tuple[SiteState, str] | None = None  # site_state and its JSON text

    def state_json(self) -> str | None:
        """``site_state`` as JSON text, dumped once per state: a learned state is ~0.5 MB and
        took ~25 ms to dump, paid when it was saved, published and recorded in each passage's
        file (the last one at the next passage's start, delaying its first early verdicts)."""
        if self.site_state is None:
            return None
        if self._state_text is None or self._state_text[0] is not self.site_state:
            self._state_text = (self.site_state, json.dumps(self.site_state.to_json()))
        return self._state_text[1]

    @property
    def site(self) -> str:
        return self.layout.site


def recording_path(data_dir: Path, site: str, pkey: str) -> Path:
    """Where the finished recording of passage key ``pkey`` belongs: one folder per UTC day."""
    return data_dir / "recordings" / site / pkey[:8] / f"{site}_{pkey}.mcap"


def _window_problem(window: WheelWindow, layout: Layout) -> str | None:
    """Why a window cannot come from this layout's segmentation (``None``: it can)."""
    groups = {g.name: g for g in layout.groups}
    for g in window.header.groups:
        if g.group not in groups:
            return f"window group {g.group!r} is not in layout {layout.site}"
        if g.rate_hz != groups[g.group].rate_hz:
            return f"window group {g.group} at {g.rate_hz} Hz, layout says {groups[g.group].rate_hz} Hz"
        known = {s.id for s in layout.sensors_in(g.group)}
        if not set(g.sensor_ids) <= known or len(set(g.sensor_ids)) != len(g.sensor_ids):
            return f"window group {g.group} names gratings that are not in the layout (or twice)"
    return None


class DetectService:
    """A detector worker on the bus.

    Parameters
    ----------
    layouts : the layout of each site this worker serves (one, or a list; site names unique).
    connect : Zenoh endpoints of the hub.
    data_dir : ``recordings/``, ``state/<site>.json`` and ``spool/<instance>/``; workers on
        one machine share it.
    instance : this worker's name in liveliness keys (default host-pid); unique on the bus.
    max_passage_s : a passage whose end has not arrived this long (data time or wall time)
        after its start is finished without verdicts, its raw data kept.  The default is
        above the segmentation's own limit (600 s), which ends even a stopped train.
    """

    def __init__(self, layouts: Layout | list[Layout], connect: list[str], data_dir: Path,
                 config: DetectorConfig | None = None, train: dict | None = None,
                 instance: str | None = None, max_passage_s: float = 660.0):
        layouts = [layouts] if isinstance(layouts, Layout) else list(layouts)
        sites = [lay.site for lay in layouts]
        if not layouts or len(set(sites)) != len(sites):
            raise ValueError(f"a detector worker needs one layout per site, got sites {sites}")
        if max_passage_s <= 0:
            raise ValueError(f"max_passage_s must be positive, got {max_passage_s}")
        self.config = config or DetectorConfig()
        self.train = train
        self.data_dir = Path(data_dir)
        self.instance = instance or instance_name()
        keys.alive(sites[0], "detect", self.instance)  # validates the instance name as a key chunk
        self.max_passage_s = max_passage_s
        self.spool_dir = self.data_dir / "spool" / self.instance
        self.throttled = ThrottledLog(logger)
        self.claims = ClaimBook()
        self.alive = ClaimBook()  # live instances per (site, role), from the alive tokens
        self._received: float | None = time.monotonic()  # receipt of the message being handled
        # Claims and "done" notices act on arrival, on Zenoh's thread, not when the worker's
        # queue reaches them: under backpressure two workers' queues lag by tens of seconds,
        # and a lagging worker must neither miss a claim decision nor re-own a finished passage.
        self._arrival_lock = threading.Lock()
        self._claims_on_arrival: dict[tuple[str, str], zenoh.LivelinessToken] = {}
        self._done_on_arrival: set[tuple[str, str]] = set()
        self._done_order: deque = deque()
        self.sites: dict[str, SiteContext] = {}
        for layout in layouts:
            state_path = self.data_dir / "state" / f"{layout.site}.json"
            self.sites[layout.site] = SiteContext(layout, layout.layout_id(), state_path,
                                                  self._load_state(state_path), Counters(), self.config)
        self.queue = SampleQueue(maxsize=QUEUE_PER_SITE * len(layouts))
        self.session = open_session("client", connect=connect)
        self._recover()
        self.subs = []
        self.tokens = []
        for ctx in self.sites.values():
            site = ctx.site
            self.subs += [self.session.declare_subscriber(keys.stage(site, stage), self.queue.callback)
                          for stage in ("raw", "wheel")]
            self.subs.append(self.session.declare_subscriber(keys.stage(site, "recording"), self._done_arrives))
            self.subs.append(self.session.declare_subscriber(keys.stage(site, "passage"),
                                                             self._live_passage_messages))
            self.subs.append(self.session.declare_subscriber(keys.detect_state(site), self.queue.callback))
            self.subs += [self.session.declare_subscriber(key, self.queue.callback)
                          for key in (keys.describer(site), keys.detector_config(site))]
            self.subs.append(self.session.liveliness().declare_subscriber(
                keys.claim_prefix(site), self.claims.callback, history=True))
            self.subs.append(self.session.liveliness().declare_subscriber(
                keys.alive_prefix(site), self.alive.callback, history=True))
            self.subs += [self.session.declare_queryable(keys.stage(site, stage), self._answer_query(ctx))
                          for stage in ("passage", "verdict", "alarm", "recording")]
            ctx.listener_probe = self.session.declare_publisher(keys.listener_probe(site))
            ctx.metrics = CounterPublisher(self.session, site, "detect", self._snapshot_of(ctx),
                                           instance=self.instance)
            self.tokens.append(self.session.liveliness().declare_token(keys.alive(site, "detect", self.instance)))
            self._fetch_config(ctx)

    def _fetch_config(self, ctx: SiteContext) -> None:
        """Ask the API (its queryable) for the site's configuration changed through it."""
        for reply in self.session.get(keys.detector_config(ctx.site), timeout=CONFIG_QUERY_TIMEOUT_S):
            if reply.ok is not None:
                self.handle(str(reply.ok.key_expr), reply.ok.payload.to_bytes())

    def _recover(self) -> None:
        """Finish the files of crashed predecessors before taking part."""
        live = live_detect_instances(self.session)
        deadline = time.monotonic() + INSTANCE_RELEASE_S
        while self.instance in live and time.monotonic() < deadline:
            time.sleep(0.5)  # a killed predecessor of the same name: the router drops its tokens soon
            live = live_detect_instances(self.session)
        if self.instance in live:
            raise ValueError(f"detector instance name {self.instance!r} is already alive on the bus")
        for path in recover_unfinished(self.data_dir / "recordings"):  # files of single-worker versions
            self._count_recovered(path)
        for path in recover_dead_spools(self.data_dir / "spool", self.data_dir / "recordings", live,
                                        self._final_path_of_spool):
            self._count_recovered(path)

    def _count_recovered(self, path: Path) -> None:
        site = path.name.rsplit("_", 1)[0]
        ctx = self.sites.get(site) or next(iter(self.sites.values()))  # a site no longer served
        ctx.counters.add("recordings_recovered")
        logger.warning("recovered %s", path)

    def _final_path_of_spool(self, name: str) -> Path:
        site, pkey = name[: -len(".mcap")].rsplit("_", 1)
        return recording_path(self.data_dir, site, pkey)

    # -- state -------------------------------------------------------------------------------
    @staticmethod
    def _load_state(path: Path) -> SiteState | None:
        try:
            return SiteState.from_json(json.loads(path.read_text()))
        except FileNotFoundError:
            return None
        except (ValueError, KeyError, TypeError) as err:
            logger.warning("site state %s unreadable (%s): starting without learned priors", path, err)
            return None

    @staticmethod
    def _save_state(ctx: SiteContext) -> None:
        ctx.state_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = ctx.state_path.with_name(f"{ctx.state_path.name}.{id(ctx)}.tmp")
        tmp.write_text(ctx.state_json())
        tmp.replace(ctx.state_path)

    # -- messages ----------------------------------------------------------------------------
    def handle(self, key: str, payload: bytes, received: float | None = None) -> None:
        """One bus message; ``received`` is its ``time.monotonic()`` of receipt (default: now)."""
        self._received = time.monotonic() if received is None else received
        parts = key.split("/")
        ctx = self.sites[parts[1]]
        stage = parts[2]
        try:
            if stage == "raw":
                self._on_raw(ctx, payload)
            elif stage == "wheel":
                self._on_window(ctx, WheelWindow.decode(payload))
            elif stage == "recording":
                self._on_done(ctx, json.loads(payload)["passage_id"])
            elif stage == "state":
                if payload != (ctx.state_json() or "").encode():  # not this worker's own, heard back
                    ctx.site_state = SiteState.from_json(json.loads(payload))
                    self._save_state(ctx)
            elif stage == "describer":
                self._on_announcement(ctx, TrainAnnouncement.model_validate_json(payload))
            elif stage == "config":
                self._on_config(ctx, ConfigChange.model_validate_json(payload))
            elif key.endswith("/start"):
                self._on_start(ctx, PassageStarted.model_validate_json(payload), parts[3])
            elif key.endswith("/progress"):
                self._on_progress(ctx, PassageProgress.model_validate_json(payload))
            else:
                self._on_passage(ctx, PassageRecord.model_validate_json(payload))
        except (ValueError, KeyError, TypeError, AttributeError, struct.error) as err:
            # ValueError covers pydantic, JSON and frame-format errors; the others are what
            # JSON of the wrong shape raises on indexing.
            ctx.counters.add(f"malformed_{stage}")
            self.throttled.warn(f"malformed {stage} message", f"{key}: {type(err).__name__}: {err}")
            if key.endswith("/start"):
                self._undeclare(self._take_claim(parts[1], parts[3]))

    def _on_raw(self, ctx: SiteContext, payload: bytes) -> None:
        batch = frames.decode(payload)
        problem = frames.mismatch_with_layout(batch, ctx.layout)
        if problem:
            ctx.counters.add("refused_raw")
            self.throttled.warn("refused raw batch", problem)
            return
        stored = frames.encode_compact(batch)
        ctx.raw_ring.append((batch.group, batch.t0_ns, stored))
        while ctx.raw_ring and ctx.raw_ring[0][1] < batch.t0_ns - PRE_BUFFER_S * 1e9:
            ctx.raw_ring.popleft()
        for p in ctx.passages.values():
            if p.record is None:
                p.raw.append(stored)
                p.last_raw_ns = max(p.last_raw_ns, batch.t0_ns)
                if p.recorder is not None and p.recorder.raw_pending == 1:  # caught up: record it now
                    p.recorder.add_latest(batch, stored)

    def _refuse_foreign(self, ctx: SiteContext, site: str, layout_id: int | None, what: str) -> bool:
        """Count and log a message of another site (or, when it names one, another layout)."""
        if site != ctx.site or layout_id not in (None, ctx.layout_id):
            ctx.counters.add("refused_foreign")
            self.throttled.warn("refused message", f"{what} from site {site!r} layout {layout_id} "
                                f"on the keys of site {ctx.site!r} (layout {ctx.layout_id})")
            return True
        return False

    def _on_announcement(self, ctx: SiteContext, announcement: TrainAnnouncement) -> None:
        if self._refuse_foreign(ctx, announcement.site, None, "train announcement"):
            return
        ctx.announcements.append(announcement)
        ctx.counters.add("trains_announced")

    def _train_for(self, ctx: SiteContext, started: PassageStarted) -> dict | None:
        """The announced train expected closest to the passage start (within its tolerance),
        else the worker's own ``train`` facts."""
        near = [a for a in ctx.announcements if abs(a.t_expected_s - started.t_start_s) <= a.tolerance_s]
        if not near:
            return self.train
        chosen = min(near, key=lambda a: abs(a.t_expected_s - started.t_start_s))
        ctx.announcements.remove(chosen)
        return chosen.train

    def _on_config(self, ctx: SiteContext, change: ConfigChange) -> None:
        if self._refuse_foreign(ctx, change.site, None, "configuration change"):
            return
        if ctx.config_change is not None and change.t_s <= ctx.config_change.t_s:
            return  # the query's answer after the live message, or a repeat
        config = DetectorConfig.model_validate(change.config)
        if config.version() != change.version:
            raise ValueError(f"configuration change says version {change.version}, its content is "
                             f"{config.version()}")
        ctx.config, ctx.config_change = config, change
        ctx.counters.add("config_changes")
        logger.warning("site %s: detector configuration %s in force for passages from now on "
                       "(changed by %s: %s)", ctx.site, change.version, change.changed_by, change.comment or "-")

    def _on_start(self, ctx: SiteContext, started: PassageStarted, key_pkey: str) -> None:
        claim = self._take_claim(ctx.site, key_pkey)
        if self._refuse_foreign(ctx, started.site, started.layout_id, "passage start"):
            self._undeclare(claim)
            return
        pkey = keys.passage_key(started.passage_id)
        if pkey != key_pkey:
            self._undeclare(claim)
            ctx.counters.add("refused_start")
            self.throttled.warn("refused passage start", f"{started.passage_id} on the key of passage {key_pkey}")
            return
        if pkey in ctx.passages or pkey in ctx.done or self._done_elsewhere(ctx, pkey):
            self._undeclare(claim)
            return
        t_from_ns = int(started.t_start_s * 1e9) - RECORDED_BEFORE_START_S * 1e9
        earlier = [b for b in ctx.raw_ring if b[1] >= t_from_ns]
        spool = RawSpool(self.spool_dir / f"{ctx.site}_{pkey}.raw")
        for _group, _t0_ns, stored in earlier:
            spool.append(stored)
        claim = claim or self.session.liveliness().declare_token(keys.claim(ctx.site, pkey, self.instance))
        ctx.passages[pkey] = TrackedPassage(started, pkey, claim, time.monotonic(), spool, ctx.config,
                                            self._train_for(ctx, started),
                                            last_raw_ns=max((b[1] for b in earlier), default=0),
                                            expected=frozenset(self.alive.holders(ctx.site, "detect")
                                                               | {self.instance}))
        ctx.counters.add("passages_claimed")

    def _on_window(self, ctx: SiteContext, window: WheelWindow) -> None:
        h = window.header
        if self._refuse_foreign(ctx, h.site, h.layout_id, "window"):
            return
        problem = _window_problem(window, ctx.layout)
        if problem:
            ctx.counters.add("refused_window")
            self.throttled.warn("refused window", problem)
            return
        pkey = keys.passage_key(h.passage_id)
        p = ctx.passages.get(pkey)
        if p is None or p.record is not None:
            ctx.counters.add("late_windows" if pkey in ctx.done else "windows_without_passage")
            self.throttled.warn("window for a passage not open here", h.passage_id)
            return
        p.windows.append(window)
        if p.recorder is not None:
            p.recorder.add_model(rec.TOPIC_WINDOW, int(h.t_center_s * 1e9), h)
        self._detect_early(ctx, p, lambda: p.detector.add_window(window))

    def _on_progress(self, ctx: SiteContext, progress: PassageProgress) -> None:
        if self._refuse_foreign(ctx, progress.site, progress.layout_id, "progress"):
            return
        p = ctx.passages.get(keys.passage_key(progress.passage_id))
        if p is None or p.record is not None:
            return  # progress of a passage not open here is only ever stale
        p.progress.append(progress)
        self._detect_early(ctx, p, lambda: p.detector.add_progress(progress))

    def _detect_early(self, ctx: SiteContext, p: TrackedPassage, step: Callable[[], EarlyVerdicts]) -> None:
        """One early step of the passage's detector; a fault in it (a detector bug) costs this
        passage its early verdicts, not the worker: the passage is judged again from its
        windows at its end (:meth:`_finish`)."""
        if p.detector is None or p.early_fault is not None:
            return
        try:
            early = step()
        except Exception as err:  # noqa: BLE001 - any detector fault; the traceback is logged
            p.early_fault = f"{type(err).__name__}: {err}"
            ctx.counters.add("early_detection_failed")
            logger.exception("passage %s: early detection failed; its verdicts wait for the passage end",
                             p.started.passage_id)
            return
        self._early(ctx, p, early)

    def _early(self, ctx: SiteContext, p: TrackedPassage, early: EarlyVerdicts) -> None:
        """Publish and record the verdicts that are decided while the train is on the array."""
        if not early.verdicts:
            return
        for v in early.verdicts:
            p.recorder.add_model(rec.TOPIC_EARLY_VERDICT, int(v.t_s * 1e9), v)
            self.session.put(keys.verdict(ctx.site, p.pkey, v.axle_index, v.side), dumps(v), **_RELIABLE)
        for a in early.alarms:
            p.recorder.add_model(rec.TOPIC_EARLY_ALARM, int(a.t_s * 1e9), a)
            self.session.put(keys.alarm(ctx.site, p.pkey, a.axle_index, a.side), dumps(a), **_RELIABLE)
        ctx.counters.add("early_verdicts", len(early.verdicts))
        ctx.counters.add("early_alarms", len(early.alarms))
        if self._received is None:
            ctx.counters.add("early_verdicts_at_ownership", len(early.verdicts))
        else:
            ctx.early_latency_s.append(time.monotonic() - self._received)

    def _on_passage(self, ctx: SiteContext, passage: PassageRecord) -> None:
        if self._refuse_foreign(ctx, passage.site, passage.layout_id, "passage"):
            return
        pkey = keys.passage_key(passage.passage_id)
        p = ctx.passages.get(pkey)
        if p is None:
            ctx.counters.add("late_passages" if pkey in ctx.done else "passages_without_start")
            self.throttled.warn("passage record without a start here", passage.passage_id)
            return
        train_id = (p.train or {}).get("train_id")
        p.record = passage.model_copy(update={"train_id": train_id}) if train_id and not passage.train_id else passage
        p.ended_mono = time.monotonic()
        if p.recorder is not None:
            self._finish(ctx, p)

    def _on_done(self, ctx: SiteContext, passage_id: str) -> None:
        """Another worker (or this one) finished the passage: stop buffering it."""
        p = ctx.passages.get(keys.passage_key(passage_id))
        if p is None:
            return
        if p.recorder is not None:
            # Two owners can only happen when claims changed mid-decision; the first file wins.
            self._abandon_file(p)
            ctx.counters.add("passages_finished_twice")
        self._drop(ctx, p)

    # -- ownership -----------------------------------------------------------------------------
    def _owns(self, ctx: SiteContext, p: TrackedPassage, now: float) -> bool | None:
        """Whether this worker owns the passage; ``None`` while the claim set is changing or a
        worker that was alive at the start has not claimed it yet."""
        holders = frozenset(self.claims.holders(ctx.site, p.pkey) | {self.instance})
        if holders != p.holders:
            p.holders, p.holders_since = holders, now
        if now - p.holders_since < CLAIM_SETTLE_S:
            return None
        still_alive = self.alive.holders(ctx.site, "detect") | {self.instance}
        if not (p.expected & still_alive) <= holders and now - p.opened_mono < CLAIM_WAIT_S:
            return None
        return rendezvous_owner(p.started.passage_id, holders) == self.instance

    def _review(self, now: float) -> None:
        """Owners open files and finish ended passages; timeouts close the rest."""
        for ctx in self.sites.values():
            while ctx.lingering and ctx.lingering[0][0] <= now:
                ctx.lingering.popleft()[1].undeclare()
            for p in list(ctx.passages.values()):
                if self._done_elsewhere(ctx, p.pkey):
                    self._on_done(ctx, p.started.passage_id)  # its message is still in the queue
                    continue
                owner = self._owns(ctx, p, now)
                if owner is None:
                    continue
                if owner and p.recorder is None:
                    self._open_file(ctx, p)
                    ctx.counters.add("passages_owned")
                elif not owner and p.recorder is not None:
                    self._abandon_file(p)
                if p.record is not None:
                    if owner:
                        self._finish(ctx, p)
                    elif now - p.ended_mono > DONE_GRACE_S:
                        ctx.counters.add("passages_dropped_unconfirmed")
                        logger.error("passage %s ended %.0f s ago and nobody finished it: buffers dropped",
                                     p.started.passage_id, DONE_GRACE_S)
                        self._drop(ctx, p)
                elif self._overdue(p, now):
                    if owner:
                        self._finish_incomplete(ctx, p, f"no passage end within {self.max_passage_s:g} s "
                                                        "of its start (segmentation lost?)")
                    else:
                        self._drop(ctx, p)

    def _overdue(self, p: TrackedPassage, now: float) -> bool:
        data_s = p.last_raw_ns / 1e9 - p.started.t_start_s
        return max(data_s, now - p.opened_mono) > self.max_passage_s

    # -- files -----------------------------------------------------------------------------------
    def _open_file(self, ctx: SiteContext, p: TrackedPassage) -> None:
        self.spool_dir.mkdir(parents=True, exist_ok=True)
        p.recorder = PassageFile(self.spool_dir / f"{ctx.site}_{p.pkey}.mcap", {
            rec.META_LAYOUT: {"layout": ctx.layout.model_dump(by_alias=True, mode="json")},
            rec.META_CONFIG: {"version": p.config.version(), "config": p.config.model_dump(mode="json"),
                              "train": p.train or {}},
            rec.META_SITE_STATE: {"state": ctx.state_json() or None},  # text: stored as dumped
            rec.META_SOFTWARE: {"version": SOFTWARE_VERSION, "worker": self.instance},
        }, ctx.layout, p.raw)
        p.detector = PassageDetector(ctx.layout, p.started, p.config, ctx.site_state, SOFTWARE_VERSION,
                                     train=p.train)
        # Buffered messages decide verdicts now, when ownership is settled (CLAIM_SETTLE_S after
        # the start): counted apart from the live latency.
        self._received = None
        p.recorder.add_model(rec.TOPIC_PASSAGE_START, int(p.started.t_start_s * 1e9), p.started)
        for w in p.windows:
            p.recorder.add_model(rec.TOPIC_WINDOW, int(w.header.t_center_s * 1e9), w.header)
            self._detect_early(ctx, p, lambda w=w: p.detector.add_window(w))
        for progress in p.progress:
            self._detect_early(ctx, p, lambda progress=progress: p.detector.add_progress(progress))
        # The spooled margin follows a few batches per message (:meth:`_copy_pending_raw`).

    def _copy_pending_raw(self) -> bool:
        """Copy a slice of every owned passage's pending raw; whether any is still pending."""
        pending = False
        for ctx in self.sites.values():
            for p in ctx.passages.values():
                if p.recorder is not None and p.recorder.raw_pending:
                    p.recorder.copy_raw(RAW_COPIED_PER_TURN)
                    pending = pending or p.recorder.raw_pending > 0
        return pending

    def _abandon_file(self, p: TrackedPassage) -> None:
        p.recorder.abandon()
        p.recorder = None
        p.detector = None

    def _place(self, ctx: SiteContext, p: TrackedPassage) -> Path:
        """Finish the spool file and move it where the passage's recording belongs."""
        final = recording_path(self.data_dir, ctx.site, p.pkey)
        final.parent.mkdir(parents=True, exist_ok=True)
        p.recorder.finish().replace(final)
        return final

    def _finish(self, ctx: SiteContext, p: TrackedPassage) -> None:
        passage = p.record
        t0 = time.perf_counter()
        try:
            # after an early fault the detector's state is half-updated: judge the windows
            # afresh, exactly as `trackside replay` does
            result = (p.detector.finish(passage) if p.early_fault is None else
                      detect_passage(ctx.layout, passage, p.windows, p.config, ctx.site_state, SOFTWARE_VERSION,
                                     p.train))
        except Exception as err:  # noqa: BLE001 - a detector fault must not cost the recording or the worker
            ctx.counters.add("detection_failed")
            logger.exception("passage %s: detectors failed (%s); raw data and windows kept", passage.passage_id, err)
            p.recorder.add_model(rec.TOPIC_PASSAGE, int(passage.t_end_s * 1e9), passage)
            self._finish_incomplete(ctx, p, f"detectors failed: {type(err).__name__}: {err}")
            return
        ctx.site_state = result.site_state
        ctx.counters.add("verdicts", len(result.verdicts))
        ctx.counters.add("alarms", len(result.alarms))
        r = p.recorder
        r.add_model(rec.TOPIC_PASSAGE, int(passage.t_end_s * 1e9), passage)
        for v in result.verdicts:
            r.add_model(rec.TOPIC_VERDICT, int(v.t_s * 1e9), v)
            r.add_json(rec.TOPIC_EVIDENCE, int(v.t_s * 1e9), "trackside.evidence/1",
                       {"axle_index": v.axle_index, "side": v.side, **result.evidence[(v.axle_index, v.side)]})
        for a in result.alarms:
            r.add_model(rec.TOPIC_ALARM, int(a.t_s * 1e9), a)
        messages = [(keys.verdict(ctx.site, p.pkey, v.axle_index, v.side), dumps(v)) for v in result.verdicts]
        messages += [(keys.alarm(ctx.site, p.pkey, a.axle_index, a.side), dumps(a)) for a in result.alarms]
        self._put(messages)  # the verdicts first; the file is finished right after
        path = self._place(ctx, p)
        index = self._index_message(ctx, p, path, passage.t_end_s, passage.axle_count,
                                    len(result.alarms), passage.train_id)
        self._put([index])
        self._remember(ctx, p, [*messages, index], also_replayed=[(keys.passage(ctx.site, p.pkey), dumps(passage))])
        self._save_state(ctx)
        self.session.put(keys.detect_state(ctx.site), ctx.state_json())
        ctx.counters.add("passages_finished")
        logger.info("passage %s: %d verdicts, %d alarms in %.0f ms, recorded %s", passage.passage_id,
                    len(result.verdicts), len(result.alarms), 1e3 * (time.perf_counter() - t0), path)
        self._drop(ctx, p)

    def _finish_incomplete(self, ctx: SiteContext, p: TrackedPassage, reason: str) -> None:
        """Keep the raw data of a passage that cannot get verdicts, and say why in the file."""
        # PassageRecorder takes its metadata at creation; this reason is only known now.
        p.recorder.add_metadata(META_INCOMPLETE, {"reason": reason, "verdicts": "none"})
        path = self._place(ctx, p)
        t_end_s = max(p.last_raw_ns / 1e9, p.started.t_start_s)
        index = self._index_message(ctx, p, path, t_end_s, 0, 0, None)
        self._put([index])
        self._remember(ctx, p, [index])
        ctx.counters.add("passages_incomplete")
        logger.warning("passage %s: %s; raw data kept in %s, no verdicts", p.started.passage_id, reason, path)
        self._drop(ctx, p)

    @staticmethod
    def _index_message(ctx: SiteContext, p: TrackedPassage, path: Path, t_end_s: float, axle_count: int,
                       alarms: int, train_id: str | None) -> tuple[str, bytes]:
        return keys.recording(ctx.site, p.pkey), json.dumps({
            "passage_id": p.started.passage_id, "site": ctx.site, "path": str(path),
            "t_start_s": p.started.t_start_s, "t_end_s": t_end_s, "axle_count": axle_count,
            "alarms": alarms, "train_id": train_id}).encode()

    def _put(self, messages: list[tuple[str, bytes]]) -> None:
        for key, payload in messages:
            self.session.put(key, payload, **_RELIABLE)

    def _remember(self, ctx: SiteContext, p: TrackedPassage, messages: list[tuple[str, bytes]],
                  also_replayed: list[tuple[str, bytes]] = ()) -> None:
        """Keep a finished passage's published results, with ``also_replayed`` (the
        segmentation's passage record), for a results subscriber that comes back."""
        with ctx.published_lock:
            ctx.published.append([*also_replayed, *messages])
        # The claim stays a while: see CLAIM_LINGER_S.
        ctx.lingering.append((time.monotonic() + CLAIM_LINGER_S, p.claim))
        p.claim = None

    @staticmethod
    def _undeclare(token: zenoh.LivelinessToken | None) -> None:
        if token is not None:
            token.undeclare()

    def _drop(self, ctx: SiteContext, p: TrackedPassage) -> None:
        p.raw.delete()
        if p.claim is not None:
            p.claim.undeclare()
        ctx.passages.pop(p.pkey, None)
        ctx.done.append(p.pkey)

    def _live_passage_messages(self, sample: zenoh.Sample) -> None:
        """Subscriber callback: queue passage messages, except another worker's replays; claim
        a new passage at once."""
        if sample.attachment is not None and sample.attachment.to_bytes() == REPLAY_ATTACHMENT:
            return
        parts = str(sample.key_expr).split("/")
        if len(parts) == 5 and parts[4] == "start" and parts[1] in self.sites:
            wanted = (parts[1], parts[3])
            with self._arrival_lock:
                if wanted not in self._claims_on_arrival and wanted not in self._done_on_arrival:
                    self._claims_on_arrival[wanted] = self.session.liveliness().declare_token(
                        keys.claim(*wanted, self.instance))
        self.queue.callback(sample)

    def _take_claim(self, site: str, pkey: str) -> zenoh.LivelinessToken | None:
        with self._arrival_lock:
            return self._claims_on_arrival.pop((site, pkey), None)

    def _done_arrives(self, sample: zenoh.Sample) -> None:
        """Subscriber callback of recording index messages: the passage is done from now on."""
        parts = str(sample.key_expr).split("/")
        if len(parts) == 4:
            with self._arrival_lock:
                if (parts[1], parts[3]) not in self._done_on_arrival:
                    self._done_on_arrival.add((parts[1], parts[3]))
                    self._done_order.append((parts[1], parts[3]))
                    if len(self._done_order) > REMEMBERED_DONE:
                        self._done_on_arrival.discard(self._done_order.popleft())
        self.queue.callback(sample)

    def _done_elsewhere(self, ctx: SiteContext, pkey: str) -> bool:
        with self._arrival_lock:
            return (ctx.site, pkey) in self._done_on_arrival

    def _answer_query(self, ctx: SiteContext):
        """Queryable callback: the remembered results of recent passages whose keys match,
        so a results subscriber (the API) can catch up with ``get`` after a restart."""
        def answer(query: zenoh.Query) -> None:
            with ctx.published_lock:
                messages = [m for passage in ctx.published for m in passage]
            for key, payload in messages:
                if query.key_expr.intersects(zenoh.KeyExpr(key)):
                    query.reply(key, payload)
        return answer

    def _republish_when_api_returns(self, ctx: SiteContext) -> None:
        listening = ctx.listener_probe.matching_status.matching
        if listening and not ctx.api_listening:
            with ctx.published_lock:
                replay = list(ctx.published)
            for messages in replay:
                for key, payload in messages:
                    self.session.put(key, payload, attachment=REPLAY_ATTACHMENT, **_RELIABLE)
            if replay:
                ctx.counters.add("republished_passages", len(replay))
                logger.info("results subscriber of site %s (re)appeared: published the last %d passages again",
                            ctx.site, len(replay))
        ctx.api_listening = listening

    # -- loop --------------------------------------------------------------------------------
    def _snapshot_of(self, ctx: SiteContext):
        def snapshot() -> dict[str, int]:
            latency_ms = 1e3 * np.array(ctx.early_latency_s or [0.0])
            return {**ctx.counters.snapshot(), "queue_dropped": self.queue.dropped,
                    "early_verdict_latency_p50_ms": int(np.ceil(np.percentile(latency_ms, 50))),
                    "early_verdict_latency_max_ms": int(np.ceil(latency_ms.max())),
                    "queue_depth": self.queue.qsize(), "open_passages": len(ctx.passages),
                    "owned_passages": sum(p.recorder is not None for p in ctx.passages.values())}
        return snapshot

    def snapshot(self) -> dict[str, int]:
        """Counters of every site summed, with the queue's."""
        total: dict[str, int] = {}
        for ctx in self.sites.values():
            for k, v in self._snapshot_of(ctx)().items():
                total[k] = max(total.get(k, 0), v) if k.endswith("_ms") else total.get(k, 0) + v
        total["queue_dropped"], total["queue_depth"] = self.queue.dropped, self.queue.qsize()
        return total

    @property
    def counters(self) -> Counters:
        """The counters of a single-site worker."""
        if len(self.sites) != 1:
            raise AttributeError("a multi-site worker has counters per site: use sites[site].counters")
        return next(iter(self.sites.values())).counters

    def run(self, stop: threading.Event) -> None:
        logger.info("detector worker %s for site(s) %s (config %s), data in %s", self.instance,
                    ", ".join(self.sites), self.config.version(), self.data_dir)
        next_review = 0.0
        copying = False
        while not stop.is_set():
            item = self.queue.get(timeout=0.0 if copying else HOUSEKEEPING_S)
            if item is not None:
                self.handle(item.key, item.payload, item.received)
            copying = self._copy_pending_raw()
            now = time.monotonic()
            if now >= next_review:
                next_review = now + HOUSEKEEPING_S
                self._review(now)
                for ctx in self.sites.values():
                    self._republish_when_api_returns(ctx)
                    ctx.metrics.maybe_publish(now, time.time())
        self.close()

    def close(self) -> None:
        for ctx in self.sites.values():
            for p in list(ctx.passages.values()):
                alone = not (self.claims.holders(ctx.site, p.pkey) - {self.instance})
                # The owner keeps what it has: workers stopped together would each leave the
                # passage to the other.  A lone claimant that had not decided yet does too.
                if p.recorder is None and alone:
                    self._open_file(ctx, p)
                if p.recorder is not None:
                    self._finish_incomplete(ctx, p, "detector shut down during the passage")
                else:
                    self._drop(ctx, p)
        for ctx in self.sites.values():
            for _due, token in ctx.lingering:
                token.undeclare()
        with self._arrival_lock:
            unprocessed, self._claims_on_arrival = list(self._claims_on_arrival.values()), {}
        for token in unprocessed:
            token.undeclare()
        for t in self.tokens:
            t.undeclare()
        for s in self.subs:
            s.undeclare()
        self.session.close()
