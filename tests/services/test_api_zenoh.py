"""The API ingesting from a real Zenoh hub on loopback: what detectors publish shows up in
the alarm list, malformed messages are counted, and /readyz reports the connection."""

import json
import time

from fastapi.testclient import TestClient

from schemas import keys
from schemas.messages import dumps
from services.api.app import create_app
from services.transport import open_session
from tests.conftest import wait_until
from tests.services.test_api_fixtures import make_alarm, make_passage, wheels


def test_messages_published_on_the_bus_reach_the_alarm_list(tmp_path, loopback_endpoint):
    hub = open_session("router", listen=[loopback_endpoint])
    publisher = open_session("client", connect=[loopback_endpoint])
    try:
        with TestClient(create_app(tmp_path / "s.sqlite", connect=[loopback_endpoint])) as c:
            assert wait_until(lambda: c.get("/readyz").status_code == 200)
            assert c.get("/readyz").json()["zenoh"] == "connected"
            p = make_passage()
            pkey = keys.passage_key(p.passage_id)
            verdicts = wheels(p, {(2, "left"): ("maintenance", 0.15)})
            publisher.put(keys.passage(p.site, pkey), dumps(p))
            for v in verdicts:
                publisher.put(keys.verdict(p.site, pkey, v.axle_index, v.side), dumps(v))
            publisher.put(keys.alarm(p.site, pkey, 2, "left"), dumps(make_alarm(verdicts[2])))
            publisher.put(keys.alarm(p.site, pkey, 1, "left"), b"garbage")
            assert wait_until(lambda: c.get("/api/v1/alarms").json() != [])
            [alarm] = c.get("/api/v1/alarms").json()
            assert (alarm["axle_index"], alarm["side"], alarm["vehicle"]) == (2, "left", "EMU-0420-1")
            assert wait_until(lambda: 'trackside_api_malformed_total{stage="alarm"} 1' in c.get("/metrics").text)
            assert c.get("/readyz").json()["detector_last_heard_s_ago"] is not None
    finally:
        publisher.close()
        hub.close()


def test_the_api_serves_while_its_hub_is_down_and_connects_when_it_comes(tmp_path, loopback_endpoint):
    with TestClient(create_app(tmp_path / "s.sqlite", connect=[loopback_endpoint])) as c:
        assert c.get("/healthz").status_code == 200
        waiting = c.get("/readyz")
        assert waiting.status_code == 503 and waiting.json()["problems"] == ["not connected to the Zenoh hub"]
        hub = open_session("router", listen=[loopback_endpoint])
        try:
            assert wait_until(lambda: c.get("/readyz").status_code == 200, timeout_s=20)
        finally:
            hub.close()


def test_readiness_follows_the_detectors_counter_reports(tmp_path, loopback_endpoint):
    hub = open_session("router", listen=[loopback_endpoint])
    detector = open_session("client", connect=[loopback_endpoint])
    try:
        app = create_app(tmp_path / "s.sqlite", connect=[loopback_endpoint], detector_silence_s=0.5)
        with TestClient(app) as c:
            assert wait_until(lambda: c.get("/readyz").json()["zenoh"] == "connected")
            time.sleep(0.6)
            silent = c.get("/readyz")
            assert silent.status_code == 503 and "no detector message" in silent.json()["problems"][0]
            report = {"site": "demo-site", "role": "detect", "instance": "host-1", "t_s": time.time(),
                      "counters": {"verdicts": 8, "alarms": 1}}
            detector.put(keys.metrics("demo-site", "detect", "host-1"), json.dumps(report))
            assert wait_until(lambda: c.get("/readyz").status_code == 200)
            text = c.get("/metrics").text
            assert ('trackside_service_counter{site="demo-site",role="detect",instance="host-1",'
                    'counter="verdicts"} 8') in text
    finally:
        detector.close()
        hub.close()
