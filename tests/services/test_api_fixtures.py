"""Builders shared by the API tests: passages, verdicts and alarms as the bus carries them, a
passage recording with raw data around a hit, and an API served by uvicorn on loopback."""

from __future__ import annotations

import json
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import uvicorn

from schemas import frames, keys
from schemas import recording as rec
from schemas.layout import default_layout
from schemas.messages import (Alarm, AxleRecord, FlatDefect, FlatResult, PassageRecord, PolygonResult,
                              WheelVerdict, alarm_id, dumps)
from services.recorder import PassageRecorder
from tests.conftest import free_port

SITE = "demo-site"
T0 = 1_797_149_702.12  # 2026-12-13T08:15:02.120Z
HIT_UE = 100.0


def make_passage(t_start_s: float = T0, train_id: str | None = "EMU-0420", axles: int = 2,
                 site: str = SITE) -> PassageRecord:
    """A passage whose axles are grouped two per vehicle (vehicle 1 = axles 1-2, ...)."""
    return PassageRecord(
        passage_id=keys.passage_id(site, t_start_s), site=site, layout_id=1, t_start_s=t_start_s,
        t_end_s=t_start_s + 15.0, direction="+x", axle_count=axles, train_id=train_id,
        axles=[AxleRecord(index=i, t_s=t_start_s + 1.0 + 0.2 * i, speed_kmh=49.8,
                          vehicle=(i + 1) // 2, axle_in_vehicle=(i - 1) % 2 + 1) for i in range(1, axles + 1)])


def make_verdict(p: PassageRecord, axle: int, side: str, tier: str = "none", depth_mm: float | None = None,
                 config_version: str = "cfg-a") -> WheelVerdict:
    t_axle = p.axles[axle - 1].t_s
    defects = [FlatDefect(t_hit_s=t_axle + 0.05, depth_mm=depth_mm, length_mm=39.0, impact_kN=131.0,
                          kind="fresh")] \
        if depth_mm is not None else []
    return WheelVerdict(passage_id=p.passage_id, site=p.site, axle_index=axle, side=side,
                        rail="north" if side == "left" else "south", t_s=t_axle, speed_kmh=49.8,
                        static_load_kN=71.2, flat=FlatResult(detected=bool(defects), defects=defects),
                        polygon=PolygonResult(detected=False), alarm=tier, software_version="0.1.0",
                        config_version=config_version)


def make_alarm(v: WheelVerdict, reason: str = "flat") -> Alarm:
    return Alarm(alarm_id=alarm_id(v.passage_id, v.axle_index, v.side), passage_id=v.passage_id, site=v.site,
                 axle_index=v.axle_index, side=v.side, tier=v.alarm, t_s=v.t_s, reason=reason)


def wheels(p: PassageRecord, faulty: dict[tuple[int, str], tuple[str, float]] | None = None,
           config_version: str = "cfg-a") -> list[WheelVerdict]:
    """One verdict per wheel; ``faulty`` maps (axle, side) to (tier, flat depth in mm)."""
    faulty = faulty or {}
    return [make_verdict(p, a.index, side, *faulty.get((a.index, side), ("none", None)),
                         config_version=config_version)
            for a in p.axles for side in ("left", "right")]


def publish(ingestor, p: PassageRecord, verdicts: list[WheelVerdict], recording: dict | None = None) -> None:
    """Feed a passage as the bus delivers it: passage, verdicts, alarms, recording index."""
    pkey = keys.passage_key(p.passage_id)
    ingestor.handle(keys.passage(p.site, pkey), dumps(p))
    for v in verdicts:
        ingestor.handle(keys.verdict(p.site, pkey, v.axle_index, v.side), dumps(v))
    for v in verdicts:
        if v.alarm != "none":
            ingestor.handle(keys.alarm(p.site, pkey, v.axle_index, v.side), dumps(make_alarm(v)))
    if recording is not None:
        ingestor.handle(keys.recording(p.site, pkey), json.dumps(recording).encode())


def _foot_batch(layout, t0_s: float, n: int, bump_rail: str | None, bump_at_s: float | None) -> bytes:
    sensors = layout.sensors_in("foot")
    lam = np.tile([s.lambda0_nm for s in sensors], (n, 1))
    if bump_rail is not None:
        t = t0_s + np.arange(n) / 5000.0
        pulse = np.exp(-0.5 * ((t - bump_at_s) / 0.002) ** 2) * HIT_UE * 1e-3  # nm at 1 pm per microstrain
        cols = [i for i, s in enumerate(sensors) if s.rail == bump_rail]
        lam[:, cols] += pulse[:, None]
    batch = frames.FrameBatch(site=SITE, group="foot", first_sample_index=int(round(t0_s * 5000)),
                              t0_ns=int(round(t0_s * 1e9)), rate_hz=5000.0, layout_id=layout.layout_id(),
                              wavelengths_nm=np.round(lam, 5))
    return frames.encode_compact(batch)


def write_recording(data_dir: Path, p: PassageRecord, verdicts: list[WheelVerdict]) -> Path:
    """A finished passage file as the detector writes it, with quiet raw foot data before
    the train and a strain pulse on the wheel's rail at each defect's hit time."""
    layout = default_layout()
    pkey = keys.passage_key(p.passage_id)
    path = Path(data_dir) / "recordings" / p.site / pkey[:8] / f"{p.site}_{pkey}.mcap"
    r = PassageRecorder(path, {rec.META_LAYOUT: {"layout": layout.model_dump(by_alias=True, mode="json")}})
    r.add_raw("foot", int((p.t_start_s - 1.0) * 1e9), _foot_batch(layout, p.t_start_s - 1.0, 50, None, None))
    for v in verdicts:
        for d in v.flat.defects:
            t0 = d.t_hit_s - 0.03
            r.add_raw("foot", int(round(t0 * 1e9)), _foot_batch(layout, t0, 300, v.rail, d.t_hit_s))
    r.add_model(rec.TOPIC_PASSAGE, int(p.t_end_s * 1e9), p)
    for v in verdicts:
        r.add_model(rec.TOPIC_VERDICT, int(v.t_s * 1e9), v)
        hits = [{"t_s": d.t_hit_s, "peak_ue": HIT_UE} for d in v.flat.defects]
        r.add_json(rec.TOPIC_EVIDENCE, int(v.t_s * 1e9), "trackside.evidence/1", {
            "axle_index": v.axle_index, "side": v.side, "flat": {"hits": hits},
            "polygon_spectrum": {"orders": [1, 2, 3], "layouts": {
                "foot": {"N1": {"pi": [1e-3, 2e-3, None], "reference_pi": [1e-3, 1e-3, 1e-3]}}}}})
    for v in verdicts:
        if v.alarm != "none":
            r.add_model(rec.TOPIC_ALARM, int(v.t_s * 1e9), make_alarm(v))
    return r.finish()


def recording_index(p: PassageRecord, path: Path, alarms: int) -> dict:
    return {"passage_id": p.passage_id, "site": p.site, "path": str(path), "t_start_s": p.t_start_s,
            "t_end_s": p.t_end_s, "axle_count": p.axle_count, "alarms": alarms, "train_id": p.train_id}


@contextmanager
def live_server(app):
    """Serve ``app`` with uvicorn on a free 127.0.0.1 port in a thread; yields the base URL."""
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning",
                                           timeout_graceful_shutdown=1, lifespan="on"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 10
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=5)
