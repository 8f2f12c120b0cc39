"""From bus messages to the store and the event stream.

:class:`Ingestor` does the work for one message and is what tests and the rebuild feed
directly; :class:`ZenohIngest` subscribes to the bus and runs an Ingestor on a worker
thread behind a bounded queue (a full queue drops and counts, never blocks Zenoh).
"""

from __future__ import annotations

import json
import logging
import queue
import sqlite3
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh
from pydantic import ValidationError

from schemas import keys
from schemas.messages import Alarm, PassageRecord, WheelVerdict
from services.api.events import Broker
from services.api.metrics import Histogram
from services.api.models import RecordingIndex
from services.api.store import Store
from services.runtime import Counters, ThrottledLog
from services.transport import open_session

logger = logging.getLogger(__name__)

STAGES = ("passage", "verdict", "alarm", "recording", "metrics")
# Messages under passage/<pkey>/ that are not the passage record (start, progress): not stored.
PASSAGE_NOTICES = ("start", "progress")


@dataclass(frozen=True)
class ServiceReport:
    """The latest counter snapshot a service instance published on ``trackside/<site>/metrics/<role>/<instance>``."""

    received: float  # time.monotonic()
    counters: dict[str, float]


class Ingestor:
    """Validates one message, writes it to the store and publishes the resulting events.

    Counters (``ingested_<stage>``, ``malformed_<stage>``) and the ingest latency (from
    receipt to commit, seconds) are what ``/metrics`` shows.
    """

    def __init__(self, store: Store, broker: Broker):
        self.store = store
        self.broker = broker
        self.counters = Counters()
        self.latency_s = Histogram()
        self.last_detector_message: float | None = None  # time.monotonic() of the last verdict/recording/report
        self._services: dict[tuple[str, str, str], ServiceReport] = {}
        self._services_lock = threading.Lock()
        self._throttled = ThrottledLog(logger)

    def handle(self, key: str, payload: bytes, received: float | None = None) -> None:
        """Ingest one message published on ``key``; ``received`` is its ``time.monotonic()`` of receipt."""
        received = time.monotonic() if received is None else received
        parts = key.split("/")
        stage = parts[2] if len(parts) > 2 and parts[2] in STAGES else "unknown"
        try:
            if stage == "passage":
                if len(parts) == 5 and parts[4] in PASSAGE_NOTICES:
                    return
                events = self.store.add_passage(PassageRecord.model_validate_json(payload))
            elif stage == "verdict":
                events = self.store.add_verdict(WheelVerdict.model_validate_json(payload))
            elif stage == "alarm":
                events = self.store.add_alarm(Alarm.model_validate_json(payload))
            elif stage == "recording":
                events = self.store.add_recording(RecordingIndex.model_validate_json(payload))
            elif stage == "metrics":
                events = self._service_report(parts, payload)
            else:
                raise ValueError(f"not a stage the API ingests (key {key!r})")
        except (ValidationError, ValueError, json.JSONDecodeError) as err:
            self.counters.add(f"malformed_{stage}")
            self._throttled.warn(f"malformed {stage} message", f"{key}: {err}")
            return
        except sqlite3.Error as err:
            self.counters.add(f"store_error_{stage}")
            self._throttled.warn("store write failed", f"{key}: {err}")
            return
        if stage in ("verdict", "recording") or (stage == "metrics" and parts[3] == "detect"):
            self.last_detector_message = time.monotonic()
        self.counters.add(f"ingested_{stage}")
        self.latency_s.observe(time.monotonic() - received)
        self.broker.publish(events)


    def _service_report(self, parts: list[str], payload: bytes) -> list:
        """Keep a service's counter snapshot (``{"counters": {name: number}, ...}``); no events."""
        if len(parts) != 5:
            raise ValueError("metrics key must be trackside/<site>/metrics/<role>/<instance>")
        report = json.loads(payload)
        counters = report.get("counters") if isinstance(report, dict) else None
        if not isinstance(counters, dict) or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in counters.values()):
            raise ValueError("metrics payload needs 'counters': {name: number}")
        with self._services_lock:
            self._services[(parts[1], parts[3], parts[4])] = ServiceReport(time.monotonic(), counters)
        return []

    def service_reports(self) -> dict[tuple[str, str, str], ServiceReport]:
        """``(site, role, instance) -> latest report`` of every service heard."""
        with self._services_lock:
            return dict(self._services)


class ZenohIngest:
    """Subscribes to ``trackside/*/{passage,verdict,alarm,recording,metrics}/**`` and feeds an Ingestor.

    The session is opened on the worker thread: a client session waits for its hub for as
    long as it takes, and the API keeps serving (``/readyz`` says "disconnected") meanwhile.
    """

    def __init__(self, ingestor: Ingestor, connect: list[str], queue_size: int = 50_000,
                 attach: Callable[[zenoh.Session], list] | None = None):
        """``attach(session)``, if given, declares more on the session once it is open (the
        configuration queryable) and returns what to undeclare at the end."""
        self.ingestor = ingestor
        self.attach = attach
        self.connect = connect
        self.queue: queue.Queue[tuple[str, bytes, float]] = queue.Queue(queue_size)
        self.session = None
        self.subs: list = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="ingest", daemon=True)
        self.thread.start()

    def _on_sample(self, sample) -> None:
        try:
            self.queue.put_nowait((str(sample.key_expr), sample.payload.to_bytes(), time.monotonic()))
        except queue.Full:
            self.ingestor.counters.add("ingest_dropped")

    def _run(self) -> None:
        session = open_session("client", connect=self.connect)
        self.subs = [session.declare_subscriber(keys.all_sites(stage), self._on_sample) for stage in STAGES]
        if self.attach is not None:
            self.subs += self.attach(session)
        self.session = session
        self._catch_up(session)
        while not self.stop.is_set():
            try:
                key, payload, received = self.queue.get(timeout=0.2)
            except queue.Empty:
                continue
            self.ingestor.handle(key, payload, received)
        for s in self.subs:
            s.undeclare()
        session.close()

    def _catch_up(self, session) -> None:
        """Ask the detector workers' queryables for the results of their recent passages, so
        an API that was down misses nothing; the store upserts, so repeats are harmless.
        Passages first: verdicts and alarms refer to them."""
        for stage in ("passage", "verdict", "alarm", "recording"):
            if self.stop.is_set():
                return
            try:
                replies = session.get(keys.all_sites(stage), timeout=5.0)
                for reply in replies:
                    if reply.ok is not None:
                        self._on_sample(reply.ok)
            except Exception as err:  # a failed catch-up must not stop live ingest
                logger.warning("catch-up query for %s failed: %s", stage, err)
                self.ingestor.counters.add("catch_up_failed")

    def connected(self) -> bool:
        """The session has a router (hub) to talk to and the worker is alive."""
        return (self.thread.is_alive() and self.session is not None
                and bool(list(self.session.info.routers_zid())))

    def close(self) -> None:
        """Stop ingesting; a worker still waiting for its hub is left to die with the process."""
        self.stop.set()
        self.thread.join(timeout=3)
