"""Detector worker: per-wheel windows in, verdicts and alarms out, one MCAP file per passage.

The worker also subscribes to the raw frames so that each passage's file holds the raw
data of both groups (with the pre-trigger margin, kept in a short ring buffer) beside the
windows, the segmentation result, the verdicts with their evidence and the alarms.
"""

from __future__ import annotations

import json
import logging
import threading
import time
import warnings
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.detect import DetectorConfig, SiteState, detect_passage
from schemas import frames, keys
from schemas import recording as rec
from schemas.layout import Layout
from schemas.messages import PassageRecord, PassageStarted, WheelWindow, dumps
from services.recorder import PassageRecorder, recover_unfinished
from services.runtime import SOFTWARE_VERSION, Counters, ThrottledLog
from services.transport import CounterPublisher, SampleQueue, declare_alive, open_session

logger = logging.getLogger(__name__)

# Raw data kept before a passage start and written to its file: the segmentation learns the
# unloaded baseline from the quiet track before a train (10 s by default), so a replay
# needs that stretch to reproduce the windows exactly.
PRE_BUFFER_S = 15.0
RECORDED_BEFORE_START_S = 14.0


@dataclass
class OpenPassage:
    started: PassageStarted
    recorder: PassageRecorder
    preview_baseline_nm: dict[str, np.ndarray]
    windows: list[WheelWindow] = field(default_factory=list)


def recording_path(data_dir: Path, site: str, passage_id: str) -> Path:
    pkey = keys.passage_key(passage_id)
    return data_dir / "recordings" / site / pkey[:8] / f"{site}_{pkey}.mcap"


class DetectService:
    def __init__(self, layout: Layout, connect: list[str], data_dir: Path,
                 config: DetectorConfig | None = None, train: dict | None = None):
        self.layout = layout
        self.layout_id = layout.layout_id()
        self.config = config or DetectorConfig()
        self.train = train
        self.data_dir = Path(data_dir)
        self.state_path = self.data_dir / "state" / f"{layout.site}.json"
        self.site_state = self._load_state()
        self.counters = Counters()
        self.throttled = ThrottledLog(logger)
        self.raw_buffer: deque[tuple[str, int, bytes]] = deque()
        self.open: dict[str, OpenPassage] = {}
        for path in recover_unfinished(self.data_dir / "recordings"):
            self.counters.add("recordings_recovered")
            logger.warning("recovered %s", path)
        self.queue = SampleQueue(maxsize=50_000)
        self.session = open_session("client", connect=connect)
        site = layout.site
        self.subs = [self.session.declare_subscriber(f"{keys.ROOT}/{site}/{stage}/**", self.queue.callback)
                     for stage in ("raw", "wheel", "passage")]
        self.alive = declare_alive(self.session, site, "detect")
        self.metrics = CounterPublisher(self.session, site, "detect", self.snapshot)

    # -- state -------------------------------------------------------------------------------
    def _load_state(self) -> SiteState | None:
        try:
            return SiteState.from_json(json.loads(self.state_path.read_text()))
        except FileNotFoundError:
            return None
        except (ValueError, KeyError, TypeError) as err:
            logger.warning("site state %s unreadable (%s): starting without learned priors",
                           self.state_path, err)
            return None

    def _save_state(self) -> None:
        self.state_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.state_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.site_state.to_json()))
        tmp.replace(self.state_path)

    # -- messages ----------------------------------------------------------------------------
    def handle(self, key: str, payload: bytes) -> None:
        stage = key.split("/")[2]
        try:
            if stage == "raw":
                self._on_raw(payload)
            elif stage == "wheel":
                self._on_window(WheelWindow.decode(payload))
            elif key.endswith("/start"):
                self._on_start(PassageStarted.model_validate_json(payload))
            else:
                self._on_passage(PassageRecord.model_validate_json(payload))
        except (ValueError, frames.FrameFormatError) as err:
            self.counters.add(f"malformed_{stage}")
            self.throttled.warn(f"malformed {stage} message", f"{key}: {err}")

    def _on_raw(self, payload: bytes) -> None:
        batch = frames.decode(payload)
        problem = frames.mismatch_with_layout(batch, self.layout)
        if problem:
            self.counters.add("refused_raw")
            self.throttled.warn("refused raw batch", problem)
            return
        stored = frames.encode_compact(batch)
        self.raw_buffer.append((batch.group, batch.t0_ns, stored))
        while self.raw_buffer and self.raw_buffer[0][1] < batch.t0_ns - PRE_BUFFER_S * 1e9:
            self.raw_buffer.popleft()
        for p in self.open.values():
            self._record_raw(p, batch, stored)

    def _refuse_foreign(self, site: str, layout_id: int, what: str) -> bool:
        if site != self.layout.site or layout_id != self.layout_id:
            self.counters.add("refused_foreign")
            self.throttled.warn("refused message", f"{what} from site {site!r} layout {layout_id}")
            return True
        return False

    def _on_start(self, started: PassageStarted) -> None:
        if self._refuse_foreign(started.site, started.layout_id, "passage start"):
            return
        if started.passage_id in self.open:
            return
        path = recording_path(self.data_dir, self.layout.site, started.passage_id)
        recorder = PassageRecorder(path, {
            rec.META_LAYOUT: {"layout": self.layout.model_dump(by_alias=True, mode="json")},
            rec.META_CONFIG: {"version": self.config.version(), "config": self.config.model_dump(mode="json"),
                              "train": self.train or {}},
            rec.META_SOFTWARE: {"version": SOFTWARE_VERSION},
        })
        t_start_ns = int(started.t_start_s * 1e9)
        earlier = [(g, t, b) for g, t, b in self.raw_buffer if t >= t_start_ns - RECORDED_BEFORE_START_S * 1e9]
        p = OpenPassage(started, recorder, self._quiet_baseline(earlier))
        for _group, _t0_ns, stored in earlier:
            self._record_raw(p, frames.decode(stored), stored)
        recorder.add_model(rec.TOPIC_PASSAGE_START, t_start_ns, started)
        self.open[started.passage_id] = p

    def _quiet_baseline(self, batches: list[tuple[str, int, bytes]]) -> dict[str, np.ndarray]:
        """Per group, the median reading over the first second of the file: the zero of the
        strain preview (the detectors use the segmentation's own baseline, not this)."""
        out = {}
        for g in self.layout.groups:
            first = [frames.decode(b).wavelengths_nm for grp, _t, b in batches if grp == g.name]
            n = max(1, round(g.rate_hz / 100))  # batches of 10 ms in one second
            lam0 = np.array([s.lambda0_nm for s in self.layout.sensors_in(g.name)])
            if first:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN column: dead grating
                    base = np.nanmedian(np.vstack(first[:n]), axis=0)
                out[g.name] = np.where(np.isnan(base), lam0, base)
            else:
                out[g.name] = lam0
        return out

    def _record_raw(self, p: OpenPassage, batch: frames.FrameBatch, stored: bytes) -> None:
        p.recorder.add_raw(batch.group, batch.t0_ns, stored)
        sensors = self.layout.sensors_in(batch.group)
        p.recorder.add_strain_preview(batch, [s.id for s in sensors], p.preview_baseline_nm[batch.group],
                                      np.array([s.k_pm_per_ue for s in sensors]))

    def _on_window(self, window: WheelWindow) -> None:
        h = window.header
        if self._refuse_foreign(h.site, h.layout_id, "window"):
            return
        p = self.open.get(h.passage_id)
        if p is None:
            self.counters.add("windows_without_passage")
            self.throttled.warn("window for an unknown passage", h.passage_id)
            return
        p.windows.append(window)
        p.recorder.add_model(rec.TOPIC_WINDOW, int(h.t_center_s * 1e9), h)

    def _on_passage(self, passage: PassageRecord) -> None:
        if self._refuse_foreign(passage.site, passage.layout_id, "passage"):
            return
        p = self.open.pop(passage.passage_id, None)
        if p is None:
            self.counters.add("passages_without_start")
            self.throttled.warn("passage record without a start", passage.passage_id)
            return
        t0 = time.perf_counter()
        result = detect_passage(self.layout, passage, p.windows, self.config, self.site_state,
                                SOFTWARE_VERSION, train=self.train)
        self.site_state = result.site_state
        self.counters.add("verdicts", len(result.verdicts))
        self.counters.add("alarms", len(result.alarms))
        t_end_ns = int(passage.t_end_s * 1e9)
        r = p.recorder
        r.add_model(rec.TOPIC_PASSAGE, t_end_ns, passage)
        for v in result.verdicts:
            r.add_model(rec.TOPIC_VERDICT, int(v.t_s * 1e9), v)
            r.add_json(rec.TOPIC_EVIDENCE, int(v.t_s * 1e9), "trackside.evidence/1",
                       {"axle_index": v.axle_index, "side": v.side, **result.evidence[(v.axle_index, v.side)]})
        for a in result.alarms:
            r.add_model(rec.TOPIC_ALARM, int(a.t_s * 1e9), a)
        path = r.finish()
        site, pkey = self.layout.site, keys.passage_key(passage.passage_id)
        for v in result.verdicts:
            self.session.put(keys.verdict(site, pkey, v.axle_index, v.side), dumps(v))
        for a in result.alarms:
            self.session.put(keys.alarm(site, pkey, a.axle_index, a.side), dumps(a))
        self.session.put(keys.recording(site, pkey), json.dumps({
            "passage_id": passage.passage_id, "site": site, "path": str(path),
            "t_start_s": passage.t_start_s, "t_end_s": passage.t_end_s,
            "axle_count": passage.axle_count, "alarms": len(result.alarms),
            "train_id": passage.train_id}).encode())
        self._save_state()
        logger.info("passage %s: %d verdicts, %d alarms in %.0f ms, recorded %s", passage.passage_id,
                    len(result.verdicts), len(result.alarms), 1e3 * (time.perf_counter() - t0), path)

    # -- loop --------------------------------------------------------------------------------
    def snapshot(self) -> dict[str, int]:
        return {**self.counters.snapshot(), "queue_dropped": self.queue.dropped,
                "queue_depth": self.queue.qsize(), "open_passages": len(self.open)}

    def run(self, stop: threading.Event) -> None:
        logger.info("detector for site %s (config %s), data in %s", self.layout.site,
                    self.config.version(), self.data_dir)
        while not stop.is_set():
            item = self.queue.get(timeout=0.2)
            if item is not None:
                self.handle(item.key, item.payload)
            self.metrics.maybe_publish(time.monotonic(), time.time())
        self.close()

    def close(self) -> None:
        for p in self.open.values():
            path = p.recorder.finish()
            logger.warning("shutdown during passage %s: raw data kept in %s, no verdicts",
                           p.started.passage_id, path)
        self.open.clear()
        self.alive.undeclare()
        for s in self.subs:
            s.undeclare()
        self.session.close()
