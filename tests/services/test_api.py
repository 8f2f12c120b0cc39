"""The API against a real store, through FastAPI's HTTP test client."""

import csv
import io

import pytest
from fastapi.testclient import TestClient

from schemas.messages import (Alarm, AxleRecord, FlatDefect, FlatResult, PassageRecord, PolygonResult, SensorHealth,
                              WheelVerdict)
from services.api.app import create_app
from services.api.models import RecordingIndex
from services.api.store import Store
from tests.services.test_api_fixtures import (make_passage, publish, recording_index, wheels,
                                              write_recording)

PID = "demo-site/2026-12-13T08:15:02.120Z"
KEY = "correct-horse-battery-staple"


def _verdict(axle, side, tier="none", flat=False):
    defects = [FlatDefect(t_hit_s=13.83, depth_mm=0.21, length_mm=39.0, impact_kN=131.0)] if flat else []
    return WheelVerdict(passage_id=PID, site="demo-site", axle_index=axle, side=side,
                        rail="north" if side == "left" else "south", t_s=13.1, speed_kmh=49.8,
                        flat=FlatResult(detected=flat, defects=defects),
                        polygon=PolygonResult(detected=False), alarm=tier,
                        software_version="0.1.0", config_version="abc")


@pytest.fixture
def client(tmp_path):
    store = Store(tmp_path / "s.sqlite")
    store.add_passage(PassageRecord(passage_id=PID, site="demo-site", layout_id=1, t_start_s=12.3, t_end_s=27.95,
                                    direction="+x", axle_count=2,
                                    axles=[AxleRecord(index=1, t_s=13.1, speed_kmh=49.8),
                                           AxleRecord(index=2, t_s=13.3, speed_kmh=49.8)],
                                    degraded=["grating NF05 dead, excluded"],
                                    sensor_health=[SensorHealth(sensor_id="NF05", status="dead", lost_fraction=1.0),
                                                   SensorHealth(sensor_id="NF06", status="ok", lost_fraction=0.01)]))
    for axle in (1, 2):
        for side in ("left", "right"):
            flat = (axle, side) == (1, "left")
            store.add_verdict(_verdict(axle, side, "maintenance" if flat else "none", flat))
    store.add_alarm(Alarm(alarm_id=f"{PID}/1/left", passage_id=PID, site="demo-site", axle_index=1,
                          side="left", tier="maintenance", t_s=13.1, reason="flat 0.21 mm"))
    store.add_alarm(Alarm(alarm_id=f"{PID}/2/right", passage_id=PID, site="demo-site", axle_index=2,
                          side="right", tier="urgent", t_s=13.0, reason="flat 0.4 mm"))
    with TestClient(create_app(tmp_path / "s.sqlite", api_key=KEY), raise_server_exceptions=False) as c:
        yield c


@pytest.fixture
def fleet(tmp_path):
    """An app fed over its ingest path with three passages of the same train (wheel 1/left of
    vehicle EMU-0420-1 alarms every time) and their recordings in the data directory."""
    app = create_app(tmp_path / "trackside.sqlite", api_key=KEY)
    passages = []
    for n, depth in enumerate((0.12, 0.15, 0.18)):
        p = make_passage(t_start_s=1_797_149_702.12 + 86_400 * n)
        verdicts = wheels(p, {(1, "left"): ("maintenance", depth)}, config_version="cfg-a" if n < 2 else "cfg-b")
        path = write_recording(tmp_path, p, verdicts)
        publish(app.state.ingestor, p, verdicts, recording_index(p, path, alarms=1))
        passages.append(p)
    with TestClient(app, raise_server_exceptions=False) as c:
        yield c, passages


def test_alarms_newest_first_and_worst_first(client):
    newest = client.get("/api/v1/alarms").json()
    assert [a["axle_index"] for a in newest] == [1, 2]
    worst = client.get("/api/v1/alarms", params={"sort": "worst"}).json()
    assert [a["tier"] for a in worst] == ["urgent", "maintenance"]
    only = client.get("/api/v1/alarms", params={"severity": "urgent"}).json()
    assert [a["side"] for a in only] == ["right"]


def test_alarm_pages_carry_the_total_count(client):
    r = client.get("/api/v1/alarms", params={"limit": 1, "offset": 1})
    assert r.headers["X-Total-Count"] == "2"
    assert len(r.json()) == 1
    client.app.state.store.add_alarm(Alarm(alarm_id=f"{PID}/2/left", passage_id=PID, site="demo-site", axle_index=2,
                                           side="left", tier="watch", t_s=13.3, reason="polygon"))
    assert client.get("/api/v1/alarms", params={"limit": 1}).headers["X-Total-Count"] == "3"


def test_train_report_has_every_wheel_in_interchange_form(client):
    r = client.get(f"/api/v1/trains/{PID}")
    assert r.status_code == 200
    report = r.json()
    assert report["axle_count"] == 2
    first = report["axles"][0]["wheels"]
    assert [w["side"] for w in first] == ["left", "right"]
    assert first[0]["flat"]["defects"][0]["depth_mm"] == 0.21
    assert first[0]["alarm"] == "maintenance"


def test_the_wheel_report_says_which_data_the_verdicts_rest_on(client):
    report = client.get(f"/api/v1/trains/{PID}/report").json()
    assert report["degraded"] == ["grating NF05 dead, excluded"]
    assert report["gratings_not_ok"] == {"NF05": "dead"} and report["observations"] == []


@pytest.mark.parametrize("params", [{"limit": 0}, {"limit": "many"}, {"severity": "panic"},
                                    {"since": 10, "until": 5}, {"sort": "random"}, {"since": "nan"},
                                    {"state": "closed"}, {"offset": -1}])
def test_bad_query_parameters_get_422_saying_why(client, params):
    r = client.get("/api/v1/alarms", params=params)
    assert r.status_code == 422
    assert "detail" in r.json()


def test_unknown_train_is_404(client):
    r = client.get("/api/v1/trains/demo-site/1999-01-01T00:00:00.000Z")
    assert r.status_code == 404
    assert "no passage" in r.json()["detail"]


@pytest.mark.parametrize("path", ["/api/v1/trains/demo-site/1999-01-01T00:00:00.000Z/report",
                                  "/api/v1/alarms/demo-site/nope/1/left",
                                  "/api/v1/wheels/EMU-9-1/1/left/history",
                                  "/api/v1/recordings/demo-site/nope/file",
                                  f"/api/v1/trains/{PID}/wheels/9/left/evidence"])
def test_unknown_ids_are_404_with_a_reason(client, path):
    r = client.get(path)
    assert r.status_code == 404
    assert r.json()["detail"].startswith("no ")


# -- acknowledgement and keys -------------------------------------------------------------------
def test_ack_needs_the_key_and_records_operator_and_comment(client):
    url = f"/api/v1/alarms/{PID}/2/right/ack"
    body = {"operator": "J. Doe", "comment": "booked for re-profiling"}
    missing = client.post(url, json=body)
    assert missing.status_code == 401 and "API key" in missing.json()["detail"]
    assert client.post(url, json=body, headers={"X-API-Key": "wrong-key-wrong-key"}).status_code == 401
    outvoted = client.post(url, json=body, headers={"X-API-Key": KEY, "Authorization": "Bearer wrong-key-wrong"})
    assert outvoted.status_code == 401  # a wrong credential is not outvoted by a right one
    ok = client.post(url, json=body, headers={"Authorization": f"Bearer {KEY}"})
    assert ok.status_code == 200
    assert (ok.json()["state"], ok.json()["acked_by"], ok.json()["ack_comment"]) == \
        ("acknowledged", "J. Doe", "booked for re-profiling")
    assert [a["alarm_id"] for a in client.get("/api/v1/alarms", params={"state": "open"}).json()] == [f"{PID}/1/left"]


def test_ack_of_unknown_alarm_is_404_and_bad_body_422(client):
    headers = {"X-API-Key": KEY}
    assert client.post("/api/v1/alarms/demo-site/nope/1/left/ack", json={"operator": "x"},
                       headers=headers).status_code == 404
    bad = client.post(f"/api/v1/alarms/{PID}/1/left/ack", json={"operator": " "}, headers=headers)
    assert bad.status_code == 422
    assert bad.json()["detail"][0]["loc"][-1] == "operator"


def test_without_a_configured_key_writes_are_refused_saying_how_to_configure(tmp_path):
    with TestClient(create_app(tmp_path / "s.sqlite")) as c:
        r = c.post(f"/api/v1/alarms/{PID}/1/left/ack", json={"operator": "x"}, headers={"X-API-Key": KEY})
    assert r.status_code == 403
    assert "TRACKSIDE_API_KEY" in r.json()["detail"]


def test_protected_reads_need_the_key(tmp_path):
    with TestClient(create_app(tmp_path / "s.sqlite", api_key=KEY, protect_reads=True)) as c:
        assert c.get("/api/v1/alarms").status_code == 401
        assert c.get("/api/v1/alarms", headers={"X-API-Key": KEY}).status_code == 200
        assert c.get("/healthz").status_code == 200


def test_read_protection_without_a_key_is_a_configuration_error(tmp_path):
    with pytest.raises(ValueError, match="no api_key"):
        create_app(tmp_path / "s.sqlite", protect_reads=True)


# -- reports, histories, recordings -----------------------------------------------------------
def test_wheel_report_as_json_and_as_csv(fleet):
    c, passages = fleet
    pid = passages[0].passage_id
    report = c.get(f"/api/v1/trains/{pid}/report").json()
    assert report["complete"] and len(report["wheels"]) == 4
    flat = report["wheels"][0]
    assert (flat["axle_index"], flat["side"], flat["vehicle"], flat["axle_in_vehicle"]) == (1, "left", "EMU-0420-1", 1)
    assert flat["flat_max_depth_mm"] == 0.12 and flat["alarm"] == "maintenance"
    for r in (c.get(f"/api/v1/trains/{pid}/report", params={"format": "csv"}),
              c.get(f"/api/v1/trains/{pid}/report", headers={"Accept": "text/csv"})):
        assert r.headers["content-type"].startswith("text/csv")
        rows = list(csv.DictReader(io.StringIO(r.text)))
        assert len(rows) == 4
        assert (rows[0]["axle_index"], rows[0]["side"], rows[0]["flat_defects"]) == ("1", "left", "0.12/39/131")
        assert rows[1]["flat_defect_count"] == "0" and rows[1]["alarm"] == "none"


def test_repeat_offender_is_escalated_and_history_shows_the_trend(fleet):
    c, passages = fleet
    alarms = c.get("/api/v1/alarms", params={"vehicle": "EMU-0420-1", "sort": "newest"}).json()
    assert [a["tier"] for a in alarms] == ["urgent", "maintenance", "maintenance"]
    assert alarms[0]["detector_tier"] == "maintenance" and "repeat offender" in alarms[0]["escalation"]
    history = c.get("/api/v1/wheels/EMU-0420-1/1/left/history").json()
    assert [p["passage_id"] for p in history["points"]] == [p.passage_id for p in passages]
    assert [p["damage_score"] for p in history["points"]] == pytest.approx([3.0, 5.4, 7.32])
    assert history["trend"]["direction"] == "worsening"
    assert history["trend"]["flat_depth_slope_mm_per_day"] == pytest.approx(0.03)
    healthy = c.get("/api/v1/wheels/EMU-0420-1/1/right/history").json()
    assert healthy["trend"]["direction"] == "stable" and healthy["points"][-1]["damage_score"] == 0.0


def test_recordings_list_their_config_versions_and_download(fleet, tmp_path):
    c, passages = fleet
    rows = c.get("/api/v1/recordings").json()
    assert [r["config_versions"] for r in rows] == [["cfg-b"], ["cfg-a"], ["cfg-a"]]
    versions = c.get("/api/v1/config/versions").json()
    assert [(v["config_version"], v["passages"]) for v in versions] == [("cfg-a", 2), ("cfg-b", 1)]
    assert versions[1]["first_passage_id"] == passages[2].passage_id
    r = c.get(rows[0]["download"])
    assert r.status_code == 200 and r.content[:8] == b"\x89MCAP0\r\n"


def test_recording_outside_the_data_dir_is_refused(fleet, tmp_path):
    c, passages = fleet
    p = passages[0]
    outside = tmp_path.parent / "elsewhere.mcap"
    c.app.state.store.add_recording(RecordingIndex(**recording_index(p, outside, alarms=1)))
    r = c.get(f"/api/v1/recordings/{p.passage_id}/file")
    assert r.status_code == 403 and "inside the data directory" in r.json()["detail"]


def test_wheel_evidence_has_strain_around_each_hit_and_the_spectrum(fleet):
    c, passages = fleet
    r = c.get(f"/api/v1/trains/{passages[0].passage_id}/wheels/1/left/evidence")
    assert r.status_code == 200
    body = r.json()
    [hit] = body["strain_around_hits"]
    assert len(hit["gratings"]) == 21 and hit["gratings"][0].startswith("N")
    peak = max(v for row in hit["strain_ue"] for v in row if v is not None)
    assert peak == pytest.approx(100.0, abs=1.0)
    assert body["evidence"]["polygon_spectrum"]["orders"] == [1, 2, 3]


# -- health ---------------------------------------------------------------------------------------
def test_metrics_count_ingested_and_malformed_messages(fleet):
    c, _ = fleet
    c.app.state.ingestor.handle("trackside/demo-site/verdict/x/1/left", b"{not json")
    text = c.get("/metrics").text
    assert 'trackside_api_ingested_total{stage="verdict"} 12' in text
    assert 'trackside_api_malformed_total{stage="verdict"} 1' in text
    assert 'trackside_store_rows{table="alarms"} 3' in text
    assert "trackside_api_ingest_latency_seconds_count 21" in text


def test_the_page_and_its_scripts_are_served(client):
    page = client.get("/")
    assert page.status_code == 200 and "Trackside control room" in page.text
    assert client.get("/static/app.js").status_code == 200


def test_an_unreadable_recording_is_a_clear_409_not_a_traceback(fleet):
    c, passages = fleet
    pid = passages[0].passage_id
    path = c.app.state.store.recording(pid)["path"]
    with open(path, "r+b") as f:
        f.write(b"garbage!" * 64)
    r = c.get(f"/api/v1/trains/{pid}/wheels/1/left/evidence")
    assert r.status_code == 409
    assert "not readable" in r.json()["detail"] and "Traceback" not in r.text


def test_every_operation_is_documented_with_a_response_schema(client):
    spec = client.get("/openapi.json").json()
    for path, methods in spec["paths"].items():
        for method, op in methods.items():
            assert op.get("description") or op.get("summary"), f"{method} {path} has no description"
            ok = next(v for k, v in op["responses"].items() if k.startswith("2"))
            assert ok.get("content"), f"{method} {path}: no documented 2xx body"
    examples = spec["components"]["schemas"]["AlarmOut"].get("examples")
    assert examples and examples[0]["alarm_id"].count("/") == 3
