"""FastAPI application: alarms and per-train wheel reports from what the detectors publish.

``create_app`` takes the store and, optionally, Zenoh endpoints to ingest from; tests build
an app on a temporary store without Zenoh.
"""

from __future__ import annotations

import json
import logging
import threading
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Literal

from fastapi import FastAPI, HTTPException, Query
from pydantic import ValidationError

from schemas import keys
from schemas.messages import Alarm, AlarmTier, PassageRecord, WheelVerdict, build_report
from services.api.store import Store
from services.runtime import SOFTWARE_VERSION, Counters
from services.transport import SampleQueue, open_session

logger = logging.getLogger(__name__)


class Ingest:
    """Zenoh subscriber feeding the store from a worker thread."""

    def __init__(self, store: Store, connect: list[str]):
        self.store = store
        self.counters = Counters()
        self.queue = SampleQueue(maxsize=50_000)
        self.session = open_session("client", connect=connect)
        self.subs = [self.session.declare_subscriber(keys.all_sites(stage), self.queue.callback)
                     for stage in ("passage", "verdict", "alarm", "recording")]
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="ingest", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            item = self.queue.get(timeout=0.2)
            if item is None:
                continue
            stage = item.key.split("/")[2]
            try:
                if stage == "passage" and not item.key.endswith("/start"):
                    self.store.add_passage(PassageRecord.model_validate_json(item.payload))
                elif stage == "verdict":
                    self.store.add_verdict(WheelVerdict.model_validate_json(item.payload))
                elif stage == "alarm":
                    self.store.add_alarm(Alarm.model_validate_json(item.payload))
                elif stage == "recording":
                    self.store.add_recording(json.loads(item.payload))
                self.counters.add(f"ingested_{stage}")
            except (ValidationError, ValueError, KeyError) as err:
                self.counters.add(f"malformed_{stage}")
                logger.warning("malformed %s message on %s: %s", stage, item.key, err)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=2)
        for s in self.subs:
            s.undeclare()
        self.session.close()


def create_app(store_path: Path, connect: list[str] | None = None) -> FastAPI:
    store = Store(store_path)
    ingest: dict[str, Ingest] = {}

    @asynccontextmanager
    async def lifespan(_app: FastAPI):
        if connect:
            ingest["zenoh"] = Ingest(store, connect)
        yield
        if "zenoh" in ingest:
            ingest.pop("zenoh").close()

    app = FastAPI(title="Trackside", version=SOFTWARE_VERSION, lifespan=lifespan,
                  description="Wayside wheel-condition monitoring: alarms, per-train wheel reports, recordings.")

    @app.get("/healthz", tags=["health"])
    def healthz() -> dict:
        return {"status": "ok"}

    @app.get("/readyz", tags=["health"])
    def readyz() -> dict:
        ok = store.writable()
        if not ok:
            raise HTTPException(503, "store is not writable")
        return {"status": "ready", "zenoh": "zenoh" in ingest}

    @app.get("/api/v1/alarms", tags=["alarms"])
    def list_alarms(
        site: str | None = None,
        severity: AlarmTier | None = Query(None, description="only alarms of this tier"),
        state: Literal["open", "acknowledged"] | None = None,
        since: float | None = Query(None, description="Unix seconds, inclusive"),
        until: float | None = Query(None, description="Unix seconds, exclusive"),
        sort: Literal["newest", "worst"] = "newest",
        limit: Annotated[int, Query(ge=1, le=1000)] = 100,
        offset: Annotated[int, Query(ge=0)] = 0,
    ) -> list[dict]:
        if since is not None and until is not None and until <= since:
            raise HTTPException(422, "until must be later than since")
        return store.alarms(site=site, tier=severity, state=state, since=since, until=until,
                            sort=sort, limit=limit, offset=offset)

    @app.get("/api/v1/trains", tags=["trains"])
    def list_trains(site: str | None = None,
                    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
                    offset: Annotated[int, Query(ge=0)] = 0) -> list[dict]:
        return store.passages(site=site, limit=limit, offset=offset)

    @app.get("/api/v1/trains/{passage_id:path}", tags=["trains"])
    def train_report(passage_id: str) -> dict:
        """Per-wheel report of one passage (interchange `trackside.report/1` passage entry)."""
        passage = store.passage(passage_id)
        if passage is None:
            raise HTTPException(404, f"no passage {passage_id!r}")
        verdicts = store.verdicts(passage_id)
        try:
            report = build_report([passage], verdicts, SOFTWARE_VERSION)
        except ValueError as err:
            raise HTTPException(409, f"verdicts of {passage_id!r} not complete yet: {err}") from None
        return report.passages[0].model_dump(mode="json")

    @app.get("/api/v1/recordings", tags=["recordings"])
    def list_recordings(site: str | None = None,
                        limit: Annotated[int, Query(ge=1, le=1000)] = 100,
                        offset: Annotated[int, Query(ge=0)] = 0) -> list[dict]:
        return store.recordings(site=site, limit=limit, offset=offset)

    return app
