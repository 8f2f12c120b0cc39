"""FastAPI application: alarms, per-train wheel reports, wheel histories, recordings, live events
and the control-room page, from what the detectors publish.

``create_app`` takes the store file and, optionally, Zenoh endpoints to ingest from; tests
build an app on a temporary store without Zenoh and feed ``app.state.ingestor`` directly.

Identifiers with '/' (passage ids ``<site>/<ISO time>``, alarm ids
``<passage_id>/<axle>/<side>``) go into paths as they are, with their slashes: the routes
use path converters, e.g. ``POST /api/v1/alarms/demo-site/2026-12-13T08:15:02.120Z/3/left/ack``.
"""

from __future__ import annotations

import asyncio
import functools
import sqlite3
import threading
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Literal

from fastapi import Depends, FastAPI, Header, HTTPException, Path as PathParam, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, JSONResponse, PlainTextResponse
from fastapi.sse import EventSourceResponse, ServerSentEvent
from fastapi.staticfiles import StaticFiles
from pydantic import SecretStr

from pipeline.alarm_policy import AlarmPolicy
from pipeline.detect import DetectorConfig
from schemas.messages import AlarmTier, ConfigChange, PassageRecord, ReportPassage, Side, build_report
from services.api import metrics
from services.api.auth import KeyCheck
from services.api.config_bus import ConfigBus
from services.api.events import OVERFLOW, Broker
from services.api.history import wheel_trend
from services.api.ingest import Ingestor, ZenohIngest
from services.api.models import (AckRequest, AlarmOut, ConfigChangeRequest, ConfigVersion, Problem, Readiness,
                                 RecordingOut, SiteConfig, TrainReport, WheelEvidence, WheelHistory)
from services.api.rebuild import open_store
from services.api.recordings import OutsideDataDir, resolve_recording, strain_around, wheel_evidence
from services.api.report import report_csv, train_report
from services.recorder import RecordingError
from services.retention import RetentionPolicy, StoredRecording, apply_deletions, plan_deletions
from services.runtime import SOFTWARE_VERSION

STATIC_DIR = Path(__file__).parent / "static"
SSE_RETRY_MS = 2000
SSE_LOG_PAGE = 1000  # events read from the store's log per query when a client resumes
TOTAL_HEADER = "X-Total-Count"

Limit = Annotated[int, Query(ge=1, le=1000, description="page size")]
Offset = Annotated[int, Query(ge=0, le=10_000_000, description="rows to skip")]
Site = Annotated[str | None, Query(min_length=1, max_length=100, description="only this site")]
UnixTime = Annotated[float | None, Query(allow_inf_nan=False, ge=0, le=1e11)]
Axle = Annotated[int, PathParam(ge=1, le=10_000)]
SiteName = Annotated[str, PathParam(pattern=r"^[a-z0-9][a-z0-9_-]*$", max_length=100,
                                    description="site name: lowercase letters, digits, '-' or '_'")]

_NOT_FOUND = {404: {"model": Problem, "description": "no such id"}}
_AUTH = {401: {"model": Problem, "description": "API key missing or wrong"},
         403: {"model": Problem, "description": "writes disabled: no API key configured"}}


def create_app(store_path: Path, connect: list[str] | None = None, *, data_dir: Path | None = None,
               api_key: SecretStr | str | None = None, protect_reads: bool = False,
               detector_silence_s: float | None = 30.0, policy: AlarmPolicy | None = None,
               sse_queue_size: int = 256, sse_stream_s: float = 15.0,
               retention: RetentionPolicy | None = None, retention_interval_s: float = 600.0) -> FastAPI:
    """Build the API.

    Parameters
    ----------
    store_path : SQLite file; rebuilt from the recordings when missing or corrupt.
    connect : Zenoh endpoints to ingest from; ``None``: no ingest (tests, read-only replicas).
    data_dir : holds ``recordings/``; served files must lie inside it.  Default: the store's folder.
    api_key : the key writes (and protected reads) need; ``None``: writes are refused.
    protect_reads : reads need the key too.
    detector_silence_s : with Zenoh configured, ``/readyz`` fails when no detector was heard
        (counter report every 5 s, verdict or recording index) for this long since start or
        since its last message; ``None``: reported, not enforced.
    policy : repeat-offender and damage-score rules applied on ingest.
    sse_queue_size : events buffered per live client before it is dropped and told to resume.
    sse_stream_s : an event stream ends after this long and the client resumes with
        ``Last-Event-ID``; this bounds how long a server shutdown waits for open streams.
    retention : age and disk budget of the recordings; applied every ``retention_interval_s``
        and never to a recording with an open alarm; ``None``: recordings are kept.
    """
    data_dir = Path(data_dir) if data_dir is not None else Path(store_path).parent
    keys_ = KeyCheck(api_key, protect_reads)
    store = open_store(Path(store_path), data_dir, policy)
    broker = Broker(sse_queue_size)
    ingestor = Ingestor(store, broker)
    config_bus = ConfigBus(store)
    bus: dict[str, ZenohIngest] = {}
    started = time.monotonic()

    stop_retention = threading.Event()

    def retention_pass() -> list[str]:
        stored = []
        for r in store.recordings_for_retention():
            try:
                path = resolve_recording(r["path"], data_dir)
                size = path.stat().st_size
            except (OutsideDataDir, OSError):
                continue
            stored.append(StoredRecording(r["passage_id"], path, r["t_end_s"], size, r["open_alarms"]))
        deleted = apply_deletions(plan_deletions(stored, retention, time.time()))
        for r in deleted:
            store.forget_recording(r.passage_id)
        return [r.passage_id for r in deleted]

    def retention_loop() -> None:
        while not stop_retention.wait(retention_interval_s):
            retention_pass()

    @asynccontextmanager
    async def lifespan(_app: FastAPI):
        if connect:
            bus["zenoh"] = ZenohIngest(ingestor, connect, attach=config_bus.attach)
        if retention is not None:
            threading.Thread(target=retention_loop, name="retention", daemon=True).start()
        yield
        stop_retention.set()
        config_bus.detach()
        if "zenoh" in bus:
            bus.pop("zenoh").close()

    app = FastAPI(title="Trackside", version=SOFTWARE_VERSION, lifespan=lifespan,
                  description="Wayside wheel-condition monitoring: alarms, per-train wheel reports, wheel "
                              "histories, recordings and live events.  Ids containing '/' are used in paths "
                              "as they are.  Writes need the configured API key (Authorization: Bearer or "
                              "X-API-Key).")
    app.state.store = store
    app.state.ingestor = ingestor
    app.state.broker = broker
    app.state.retention_pass = retention_pass
    # Declared only when reads are protected, so the OpenAPI schema says which operations need the key.
    read = [Depends(keys_.require_key)] if protect_reads else []

    @app.exception_handler(sqlite3.OperationalError)
    async def _store_busy(_request: Request, err: sqlite3.OperationalError) -> JSONResponse:
        return JSONResponse({"detail": f"store unavailable, retry: {err}"}, status_code=503)

    # -- page --------------------------------------------------------------------------------
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.get("/", include_in_schema=False)
    def page() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html")

    # -- health ------------------------------------------------------------------------------
    @app.get("/healthz", tags=["health"])
    def healthz() -> dict:
        """The process is up and answering."""
        return {"status": "ok"}

    @app.get("/readyz", tags=["health"], response_model=Readiness,
             responses={503: {"model": Readiness, "description": "not ready, with the reasons"}})
    def readyz() -> JSONResponse:
        """Ready when the store is writable, Zenoh (if configured) is connected, and detectors
        were heard recently enough (if ``detector_silence_s`` is configured)."""
        problems = []
        if not store.writable():
            problems.append("store is not writable")
        zenoh = "not configured"
        if connect:
            zenoh = "connected" if "zenoh" in bus and bus["zenoh"].connected() else "disconnected"
            if zenoh == "disconnected":
                problems.append("not connected to the Zenoh hub")
        last = ingestor.last_detector_message
        silent_s = time.monotonic() - (last if last is not None else started)
        if connect and detector_silence_s is not None and silent_s > detector_silence_s:
            problems.append(f"no detector message for {silent_s:.0f} s (limit {detector_silence_s:.0f} s)")
        body = Readiness(status="not ready" if problems else "ready", problems=problems, zenoh=zenoh,
                         detector_last_heard_s_ago=None if last is None else round(time.monotonic() - last, 1))
        return JSONResponse(body.model_dump(), status_code=503 if problems else 200)

    @app.get("/metrics", tags=["health"], response_class=PlainTextResponse)
    def prometheus_metrics() -> PlainTextResponse:
        """Prometheus text format: ingested and malformed messages, stored rows, ingest latency."""
        counts = ingestor.counters.snapshot()
        by = lambda prefix: {k[len(prefix):]: v for k, v in counts.items() if k.startswith(prefix)}  # noqa: E731
        lines = metrics.family("trackside_api_ingested_total", "counter", "messages ingested, by stage",
                               by("ingested_"), "stage")
        lines += metrics.family("trackside_api_malformed_total", "counter", "messages refused as malformed",
                                by("malformed_"), "stage")
        lines += metrics.family("trackside_api_store_errors_total", "counter", "messages the store failed to write",
                                by("store_error_"), "stage")
        lines += metrics.family("trackside_api_ingest_dropped_total", "counter",
                                "messages dropped because the ingest queue was full",
                                {"": counts.get("ingest_dropped", 0)})
        lines += metrics.family("trackside_store_rows", "gauge", "rows in the store", store.totals(), "table")
        lines += metrics.family("trackside_open_alarms", "gauge", "open alarms, by tier",
                                {t: store.open_alarms_by_tier().get(t, 0) for t in ("watch", "maintenance", "urgent")},
                                "tier")
        lines += metrics.family("trackside_api_sse_clients", "gauge", "connected event-stream clients",
                                {"": broker.clients()})
        lines += metrics.family("trackside_api_sse_dropped_clients_total", "counter",
                                "event-stream clients dropped for reading too slowly", {"": broker.dropped_clients})
        reports = ingestor.service_reports()
        now = time.monotonic()
        lines += metrics.labelled("trackside_service_counter", "gauge",
                                  "latest counters each service instance published on trackside/<site>/metrics/**",
                                  {(("site", s), ("role", r), ("instance", i), ("counter", k)): v
                                   for (s, r, i), rep in reports.items() for k, v in rep.counters.items()})
        lines += metrics.labelled("trackside_service_last_heard_seconds", "gauge",
                                  "seconds since each service instance last published its counters",
                                  {(("site", s), ("role", r), ("instance", i)): round(now - rep.received, 3)
                                   for (s, r, i), rep in reports.items()})
        lines += ingestor.latency_s.lines("trackside_api_ingest_latency_seconds",
                                          "from receipt of a message to its commit in the store")
        return PlainTextResponse("\n".join(lines) + "\n", media_type="text/plain; version=0.0.4")

    # -- alarms ------------------------------------------------------------------------------
    @app.get("/api/v1/alarms", tags=["alarms"], dependencies=read, response_model=list[AlarmOut],
             responses={422: {"description": "bad filter, with what is wrong"}})
    async def list_alarms(
        response: Response,
        site: Site = None,
        severity: AlarmTier | None = Query(None, description="only alarms of this tier (after escalation)"),
        state: Literal["open", "acknowledged"] | None = None,
        vehicle: Annotated[str | None, Query(min_length=1, max_length=200,
                                             description="'<train_id>-<vehicle number>'")] = None,
        since: UnixTime = None,
        until: UnixTime = None,
        sort: Literal["newest", "worst"] = Query("newest", description="newest first, or worst tier first"),
        limit: Limit = 100,
        offset: Offset = 0,
    ) -> list[dict]:
        """Alarms, one page; the number matching the filters is in the ``X-Total-Count`` header."""
        if since is not None and until is not None and until <= since:
            raise HTTPException(422, "until must be later than since")
        # async with one hop to a worker thread: the busiest read, so FastAPI's own per-step
        # thread hops of a sync route are avoided, and the event loop never waits on SQLite.
        rows, total = await run_in_threadpool(functools.partial(
            store.alarms, site=site, tier=severity, state=state, since=since, until=until, vehicle=vehicle,
            sort=sort, limit=limit, offset=offset))
        response.headers[TOTAL_HEADER] = str(total)
        return rows

    @app.post("/api/v1/alarms/{alarm_id:path}/ack", tags=["alarms"], response_model=AlarmOut,
              dependencies=[Depends(keys_.require_write)], responses={**_NOT_FOUND, **_AUTH})
    def acknowledge(alarm_id: str, body: AckRequest) -> dict:
        """Acknowledge an alarm, with the operator's name and a comment."""
        done = store.acknowledge(alarm_id, body.operator.strip(), body.comment, time.time())
        if done is None:
            raise HTTPException(404, f"no alarm {alarm_id!r}")
        row, events = done
        broker.publish(events)
        return row

    @app.get("/api/v1/alarms/{alarm_id:path}", tags=["alarms"], dependencies=read, response_model=AlarmOut,
             responses=_NOT_FOUND)
    def get_alarm(alarm_id: str) -> dict:
        row = store.alarm(alarm_id)
        if row is None:
            raise HTTPException(404, f"no alarm {alarm_id!r}")
        return row

    # -- trains ------------------------------------------------------------------------------
    @app.get("/api/v1/trains", tags=["trains"], dependencies=read, response_model=list[PassageRecord])
    def list_trains(response: Response, site: Site = None, limit: Limit = 100, offset: Offset = 0) -> list[dict]:
        """Passages, newest first; the total is in ``X-Total-Count``."""
        rows, total = store.passages(site=site, limit=limit, offset=offset)
        response.headers[TOTAL_HEADER] = str(total)
        return rows

    def _passage(passage_id: str) -> PassageRecord:
        passage = store.passage(passage_id)
        if passage is None:
            raise HTTPException(404, f"no passage {passage_id!r}")
        return passage

    @app.get("/api/v1/trains/{passage_id:path}/report", tags=["trains"], dependencies=read,
             response_model=TrainReport,
             responses={**_NOT_FOUND, 200: {"content": {"text/csv": {"schema": {"type": "string"}}},
                                            "description": "JSON, or CSV with ?format=csv or Accept: text/csv"}})
    def wheel_report(passage_id: str, format: Literal["json", "csv"] | None = Query(
            None, description="csv for maintenance systems (or send Accept: text/csv)"),
            accept: Annotated[str | None, Header(include_in_schema=False)] = None):
        """Per-wheel report: axle, side, speed, load, flat defects with sizes, polygon order and
        level, alarm tier (after escalation), vehicle identity and damage score."""
        passage = _passage(passage_id)
        report = train_report(passage, store.verdicts(passage_id), store.passage_alarms(passage_id),
                              store.wheel_identities(passage_id))
        if format == "csv" or (format is None and accept is not None and "text/csv" in accept):
            name = passage_id.replace("/", "_").replace(":", "")
            return Response(report_csv(report), media_type="text/csv; charset=utf-8",
                            headers={"Content-Disposition": f'attachment; filename="{name}.csv"'})
        return report

    @app.get("/api/v1/trains/{passage_id:path}/wheels/{axle}/{side}/evidence", tags=["trains"],
             dependencies=read, response_model=WheelEvidence,
             responses={**_NOT_FOUND, 409: {"model": Problem, "description": "recording not readable"}})
    def wheel_detail(passage_id: str, axle: Axle, side: Side) -> dict:
        """The detector's evidence for one wheel (flat hits, polygon spectrum) and the rail-foot
        strain around each hit, from the passage's recording."""
        verdict = next((v for v in store.verdicts(passage_id) if (v.axle_index, v.side) == (axle, side)), None)
        if verdict is None:
            raise HTTPException(404, f"no verdict for {passage_id!r} axle {axle} {side}")
        path = _recording_path(passage_id)
        try:
            evidence = wheel_evidence(path, axle, side)
            hits = [h["t_s"] for h in (evidence or {}).get("flat", {}).get("hits", [])]
            strain = strain_around(path, verdict.rail, hits) if hits else []
        except RecordingError as err:
            raise HTTPException(409, f"recording of {passage_id!r} is not readable: {err}") from None
        return {"passage_id": passage_id, "axle_index": axle, "side": side, "rail": verdict.rail,
                "verdict": verdict.model_dump(mode="json", by_alias=True), "evidence": evidence,
                "strain_around_hits": strain}

    @app.get("/api/v1/trains/{passage_id:path}", tags=["trains"], dependencies=read, response_model=ReportPassage,
             responses={**_NOT_FOUND, 409: {"model": Problem, "description": "verdicts not complete yet"}})
    def interchange_report(passage_id: str) -> dict:
        """Per-wheel report of one passage in the interchange form (``trackside.report/1`` passage entry)."""
        passage = _passage(passage_id)
        verdicts = store.verdicts(passage_id)
        pending = [f"{v.axle_index}/{v.side}" for v in verdicts if v.polygon.status == "pending"]
        if pending:
            raise HTTPException(409, f"verdicts of {passage_id!r} not final yet: polygon pending on {pending}")
        try:
            report = build_report([passage], verdicts, SOFTWARE_VERSION)
        except ValueError as err:
            raise HTTPException(409, f"verdicts of {passage_id!r} not complete yet: {err}") from None
        return report.passages[0].model_dump(mode="json")

    # -- wheels ------------------------------------------------------------------------------
    @app.get("/api/v1/wheels/{vehicle:path}/{axle}/{side}/history", tags=["wheels"], dependencies=read,
             response_model=WheelHistory, responses=_NOT_FOUND)
    def wheel_history(vehicle: str, axle: Axle, side: Side,
                      limit: Annotated[int, Query(ge=1, le=10_000)] = 1000) -> WheelHistory:
        """A wheel's verdicts across passages and sites, oldest first, with its trend.  A wheel
        is ``vehicle`` = ``<train_id>-<vehicle number>``, ``axle`` = axle in that vehicle
        (from 1 at the vehicle's leading end), ``side`` in the direction of travel."""
        points = store.wheel_history(vehicle, axle, side, limit)
        if not points:
            raise HTTPException(404, f"no history for wheel {vehicle!r} axle {axle} {side}")
        return WheelHistory(vehicle=vehicle, axle_in_vehicle=axle, side=side, points=points,
                            trend=wheel_trend(points))

    # -- recordings and configuration --------------------------------------------------------
    @app.get("/api/v1/recordings", tags=["recordings"], dependencies=read, response_model=list[RecordingOut])
    def list_recordings(response: Response, site: Site = None, limit: Limit = 100, offset: Offset = 0) -> list[dict]:
        """Recording index, newest first, with the configuration versions that decided each passage."""
        rows, total = store.recordings(site=site, limit=limit, offset=offset)
        response.headers[TOTAL_HEADER] = str(total)
        return [{**r, "download": f"/api/v1/recordings/{r['passage_id']}/file"} for r in rows]

    def _recording_path(passage_id: str) -> Path:
        entry = store.recording(passage_id)
        if entry is None:
            raise HTTPException(404, f"no recording of passage {passage_id!r}")
        try:
            path = resolve_recording(entry["path"], data_dir)
        except OutsideDataDir as err:
            raise HTTPException(403, str(err)) from None
        if not path.is_file():
            raise HTTPException(404, f"recording file of {passage_id!r} is gone from the data directory")
        return path

    @app.get("/api/v1/recordings/{passage_id:path}/file", tags=["recordings"], dependencies=read,
             response_class=FileResponse,
             responses={**_NOT_FOUND, 403: {"description": "indexed path lies outside the data directory"},
                        200: {"content": {"application/octet-stream": {}}, "description": "the MCAP file"}})
    def download_recording(passage_id: str) -> FileResponse:
        """The passage's MCAP file (raw data, windows, verdicts, evidence, alarms)."""
        path = _recording_path(passage_id)
        return FileResponse(path, media_type="application/octet-stream", filename=path.name)

    @app.get("/api/v1/config/versions", tags=["configuration"], dependencies=read,
             response_model=list[ConfigVersion])
    def config_versions() -> list[dict]:
        """Detector configuration versions, oldest first: who put each in force through the API,
        when and why, and the passages and recordings it decided (from the verdicts' version)."""
        return store.config_versions()

    @app.get("/api/v1/sites/{site}/config", tags=["configuration"], dependencies=read, response_model=SiteConfig)
    def site_config(site: SiteName) -> SiteConfig:
        """The detector configuration in force at a site: its latest change through the API, or
        the defaults (``source: default``) when none was made."""
        change = next((c for c in store.latest_config_changes() if c.site == site), None)
        if change is None:
            default = DetectorConfig()
            return SiteConfig(site=site, version=default.version(), config=default.model_dump(mode="json"),
                              source="default", changed_by=None, comment=None, t_s=None)
        return SiteConfig(site=site, version=change.version, config=change.config, source="api",
                          changed_by=change.changed_by, comment=change.comment, t_s=change.t_s)

    @app.post("/api/v1/sites/{site}/config", tags=["configuration"], status_code=201, response_model=SiteConfig,
              dependencies=[Depends(keys_.require_write)],
              responses={**_AUTH, 422: {"description": "not a valid detector configuration: the field and why"}})
    def change_site_config(site: SiteName, body: ConfigChangeRequest) -> SiteConfig:
        """Put a new detector configuration in force at a site, for passages that start after the
        workers receive it.  Recorded (who, when, why), put on ``trackside/<site>/config/detect``
        and served there to workers that query."""
        change = ConfigChange(site=site, version=body.config.version(), config=body.config.model_dump(mode="json"),
                              changed_by=body.operator.strip(), comment=body.comment, t_s=time.time())
        store.add_config_change(change)
        published = config_bus.publish(change)
        return SiteConfig(site=site, version=change.version, config=change.config, source="api",
                          changed_by=change.changed_by, comment=change.comment, t_s=change.t_s, published=published)

    # -- live events -------------------------------------------------------------------------
    @app.get("/api/v1/events", tags=["events"], dependencies=read, response_class=EventSourceResponse)
    async def events(last_event_id: Annotated[str | None, Header(max_length=100)] = None) -> AsyncIterator[ServerSentEvent]:
        """Server-sent events ``passage``, ``alarm`` (new), ``escalation`` (an alarm's tier went
        up, e.g. the final verdict found a polygon after the early flat alarm) and ``ack``
        (data: JSON), in order.  Send
        ``Last-Event-ID`` to resume after a given event.  A client that reads too slowly gets
        an ``overflow`` event and the stream ends: reconnect with ``Last-Event-ID``.  Streams also
        end after ``sse_stream_s`` (browsers reconnect on their own, resuming where they were)."""
        sub = broker.subscribe()  # before reading the log, so nothing falls between the two
        try:
            yield ServerSentEvent(comment="trackside events", retry=SSE_RETRY_MS)
            last_seq = -1
            cursor = last_event_id
            while True:
                batch = await run_in_threadpool(store.events_after, cursor, SSE_LOG_PAGE)
                for e in batch:
                    last_seq = store.event_seq(e)
                    yield ServerSentEvent(data=e.data, event=e.kind, id=e.id)
                if len(batch) < SSE_LOG_PAGE:
                    break
                cursor = batch[-1].id
            if last_seq < 0 and last_event_id is not None:
                epoch, _, seq = last_event_id.partition(":")
                last_seq = int(seq) if epoch == store.epoch and seq.isdigit() else -1
            ends = time.monotonic() + sse_stream_s
            while (left_s := ends - time.monotonic()) > 0:
                try:
                    e = await asyncio.wait_for(sub.queue.get(), timeout=left_s)
                except TimeoutError:
                    return
                if e is OVERFLOW:
                    yield ServerSentEvent(event="overflow", data={
                        "detail": "this client fell behind and was dropped; reconnect with Last-Event-ID",
                        "last_event_id": f"{store.epoch}:{last_seq}"})
                    return
                if store.event_seq(e) <= last_seq:
                    continue
                last_seq = store.event_seq(e)
                yield ServerSentEvent(data=e.data, event=e.kind, id=e.id)
        finally:
            broker.unsubscribe(sub)

    return app
