"""The API against a real store, through FastAPI's HTTP test client."""

import pytest
from fastapi.testclient import TestClient

from schemas.messages import Alarm, AxleRecord, FlatDefect, FlatResult, PassageRecord, PolygonResult, WheelVerdict
from services.api.app import create_app
from services.api.store import Store

PID = "demo-site/2026-12-13T08:15:02.120Z"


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
                                           AxleRecord(index=2, t_s=13.3, speed_kmh=49.8)]))
    for axle in (1, 2):
        for side in ("left", "right"):
            flat = (axle, side) == (1, "left")
            store.add_verdict(_verdict(axle, side, "maintenance" if flat else "none", flat))
    store.add_alarm(Alarm(alarm_id=f"{PID}/1/left", passage_id=PID, site="demo-site", axle_index=1,
                          side="left", tier="maintenance", t_s=13.1, reason="flat 0.21 mm"))
    store.add_alarm(Alarm(alarm_id=f"{PID}/2/right", passage_id=PID, site="demo-site", axle_index=2,
                          side="right", tier="urgent", t_s=13.0, reason="flat 0.4 mm"))
    with TestClient(create_app(tmp_path / "s.sqlite")) as c:
        yield c


def test_alarms_newest_first_and_worst_first(client):
    newest = client.get("/api/v1/alarms").json()
    assert [a["axle_index"] for a in newest] == [1, 2]
    worst = client.get("/api/v1/alarms", params={"sort": "worst"}).json()
    assert [a["tier"] for a in worst] == ["urgent", "maintenance"]
    only = client.get("/api/v1/alarms", params={"severity": "urgent"}).json()
    assert [a["side"] for a in only] == ["right"]


def test_train_report_has_every_wheel_in_interchange_form(client):
    r = client.get(f"/api/v1/trains/{PID}")
    assert r.status_code == 200
    report = r.json()
    assert report["axle_count"] == 2
    first = report["axles"][0]["wheels"]
    assert [w["side"] for w in first] == ["left", "right"]
    assert first[0]["flat"]["defects"][0]["depth_mm"] == 0.21
    assert first[0]["alarm"] == "maintenance"


@pytest.mark.parametrize("params", [{"limit": 0}, {"limit": "many"}, {"severity": "panic"},
                                    {"since": 10, "until": 5}, {"sort": "random"}])
def test_bad_query_parameters_get_422_saying_why(client, params):
    r = client.get("/api/v1/alarms", params=params)
    assert r.status_code == 422
    assert "detail" in r.json()


def test_unknown_train_is_404(client):
    r = client.get("/api/v1/trains/demo-site/1999-01-01T00:00:00.000Z")
    assert r.status_code == 404
    assert "no passage" in r.json()["detail"]
