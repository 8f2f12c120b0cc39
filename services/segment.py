"""Segmentation service: raw frame batches in, passages and per-wheel windows out."""

from __future__ import annotations

import logging
import threading
import time

import zenoh

from pipeline.segmentation import Segmenter
from schemas import frames, keys
from schemas.layout import Layout
from schemas.messages import PassageProgress, PassageRecord, PassageStarted, WheelWindow, dumps
from services.runtime import Counters, ThrottledLog
from services.transport import CounterPublisher, SampleQueue, declare_alive, open_session

logger = logging.getLogger(__name__)

# Passages and windows are few and each one matters: wait for room rather than drop.
_RELIABLE = {"congestion_control": zenoh.CongestionControl.BLOCK}


class SegmentService:
    def __init__(self, layout: Layout, connect: list[str], train: dict | None = None):
        self.layout = layout
        self.layout_id = layout.layout_id()
        self.train = train
        self.segmenter = Segmenter(layout, train=train)
        self.counters = Counters()
        self.throttled = ThrottledLog(logger)
        # 50 s of raw batches: a stalled segmenter drops and counts instead of growing.
        self.queue = SampleQueue(maxsize=5_000)
        self.session = open_session("client", connect=connect)
        self.sub = self.session.declare_subscriber(keys.raw(layout.site, "*"), self.queue.callback)
        self.alive = declare_alive(self.session, layout.site, "segment")
        self.metrics = CounterPublisher(self.session, layout.site, "segment", self.snapshot)

    def handle(self, payload: bytes) -> None:
        try:
            batch = frames.decode(payload)
        except frames.FrameFormatError as err:
            self.counters.add("malformed_batches")
            self.throttled.warn("malformed frame batch", str(err))
            return
        problem = frames.mismatch_with_layout(batch, self.layout)
        if problem:
            self.counters.add("refused_batches")
            self.throttled.warn("refused frame batch", problem)
            return
        self.counters.add(f"frames_{batch.group}", batch.frame_count)
        try:
            events = self.segmenter.feed(batch.group, batch.first_sample_index, batch.t0_ns / 1e9,
                                         batch.wavelengths_nm)
        except ValueError as err:
            self.counters.add("refused_batches")
            self.throttled.warn("segmenter refused batch", str(err))
            return
        except Exception:  # noqa: BLE001 - a segmenter bug must not stop the site's segmentation
            self.counters.add("segmenter_faults")
            logger.exception("segmenter failed on a %s batch: segmentation starts afresh (a passage open now "
                             "is not ended here; the detector keeps its raw data)", batch.group)
            self.segmenter = Segmenter(self.layout, train=self.train)
            return
        self.publish(events)

    def publish(self, events: list) -> None:
        site = self.layout.site
        for ev in events:
            if isinstance(ev, PassageStarted):
                self.session.put(keys.passage_start(site, keys.passage_key(ev.passage_id)), dumps(ev), **_RELIABLE)
                logger.info("passage %s started", ev.passage_id)
            elif isinstance(ev, WheelWindow):
                h = ev.header
                self.session.put(keys.wheel(site, keys.passage_key(h.passage_id), h.axle_index, h.side),
                                 ev.encode(), **_RELIABLE)
                self.counters.add("windows")
            elif isinstance(ev, PassageProgress):
                self.session.put(keys.passage_progress(site, keys.passage_key(ev.passage_id)), dumps(ev),
                                 **_RELIABLE)
                self.counters.add("progress")
            elif isinstance(ev, PassageRecord):
                self.session.put(keys.passage(site, keys.passage_key(ev.passage_id)), dumps(ev), **_RELIABLE)
                self.counters.add("passages")
                logger.info("passage %s ended: %d axles, direction %s%s%s", ev.passage_id, ev.axle_count,
                            ev.direction, f", degraded: {ev.degraded}" if ev.degraded else "",
                            f", observed: {ev.observations}" if ev.observations else "")

    def snapshot(self) -> dict[str, int]:
        return {**self.counters.snapshot(), **{f"segmenter_{k}": v for k, v in self.segmenter.counters.items()},
                "queue_dropped": self.queue.dropped, "queue_depth": self.queue.qsize()}

    def run(self, stop: threading.Event) -> None:
        logger.info("segmenting site %s (layout %d) ", self.layout.site, self.layout_id)
        while not stop.is_set():
            item = self.queue.get(timeout=0.2)
            if item is not None:
                self.handle(item.payload)
            self.metrics.maybe_publish(time.monotonic(), time.time())
        self.publish(self.segmenter.flush())
        self.close()

    def close(self) -> None:
        self.alive.undeclare()
        self.sub.undeclare()
        self.session.close()
