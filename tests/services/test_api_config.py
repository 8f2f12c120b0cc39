"""Detector configuration changes through the API: validated, recorded with who/when/why,
put on the bus, served to workers that ask later, and listed with the passages they decided."""

import time

from fastapi.testclient import TestClient

from pipeline.detect import DetectorConfig
from schemas import keys
from schemas.messages import ConfigChange
from services.api.app import create_app
from services.transport import open_session
from tests.conftest import wait_until
from tests.services.test_api_fixtures import (SITE, make_passage, publish, recording_index, wheels,
                                              write_recording)

KEY = "correct-horse-battery-staple"
AUTH = {"X-API-Key": KEY}
STRICTER = {"alarm_policy": {"repeat_offender": {"passages": 2, "steps": 1}}}


def _change(c, config=STRICTER, site=SITE, **extra):
    body = {"config": config, "operator": "J. Doe", "comment": "escalate after two passages", **extra}
    return c.post(f"/api/v1/sites/{site}/config", json=body, headers=AUTH)


def test_a_change_needs_the_key_is_recorded_and_becomes_the_sites_configuration(tmp_path):
    with TestClient(create_app(tmp_path / "s.sqlite", api_key=KEY)) as c:
        before = c.get(f"/api/v1/sites/{SITE}/config").json()
        assert (before["source"], before["version"]) == ("default", DetectorConfig().version())
        assert c.post(f"/api/v1/sites/{SITE}/config", json={"config": STRICTER, "operator": "x"}).status_code == 401
        made = _change(c)
        assert made.status_code == 201
        expected = DetectorConfig.model_validate(STRICTER)
        assert made.json()["version"] == expected.version() != before["version"]
        assert made.json()["published"] is False  # no bus configured
        now = c.get(f"/api/v1/sites/{SITE}/config").json()
        assert (now["source"], now["version"], now["changed_by"]) == ("api", expected.version(), "J. Doe")
        assert now["config"]["alarm_policy"]["repeat_offender"]["passages"] == 2
        assert c.get("/api/v1/sites/other-site/config").json()["source"] == "default"


def test_an_invalid_configuration_is_refused_naming_the_field(tmp_path):
    with TestClient(create_app(tmp_path / "s.sqlite", api_key=KEY)) as c:
        wrong_type = _change(c, config={"flat": {"min_speed_kmh": "fast"}})
        assert wrong_type.status_code == 422
        assert wrong_type.json()["detail"][0]["loc"] == ["body", "config", "flat", "min_speed_kmh"]
        unknown = _change(c, config={"flat": {"min_sped_kmh": 3.0}})
        assert unknown.status_code == 422 and "min_sped_kmh" in unknown.json()["detail"][0]["loc"]
        assert _change(c, site="Bad Site").status_code == 422
        assert c.get(f"/api/v1/sites/{SITE}/config").json()["source"] == "default"


def test_versions_list_who_changed_them_and_the_passages_they_decided(tmp_path):
    app = create_app(tmp_path / "trackside.sqlite", api_key=KEY)
    with TestClient(app) as c:
        version = _change(c).json()["version"]
        listed = {v["config_version"]: v for v in c.get("/api/v1/config/versions").json()}
        assert listed[version]["passages"] == 0
        assert [(ch["changed_by"], ch["comment"]) for ch in listed[version]["changes"]] == \
            [("J. Doe", "escalate after two passages")]
        for n in range(2):
            p = make_passage(t_start_s=1_797_149_702.12 + 3600 * n)
            verdicts = wheels(p, config_version=version)
            publish(app.state.ingestor, p, verdicts, recording_index(p, write_recording(tmp_path, p, verdicts), 0))
        listed = {v["config_version"]: v for v in c.get("/api/v1/config/versions").json()}
        assert (listed[version]["passages"], listed[version]["recordings"]) == (2, 2)
        assert listed[version]["first_passage_id"] == make_passage().passage_id


def test_a_change_is_put_on_the_bus_and_served_to_a_worker_that_asks_later(tmp_path, loopback_endpoint):
    hub = open_session("router", listen=[loopback_endpoint])
    worker = open_session("client", connect=[loopback_endpoint])
    heard = []
    sub = worker.declare_subscriber(keys.detector_config(SITE), lambda s: heard.append(s.payload.to_bytes()))
    try:
        with TestClient(create_app(tmp_path / "s.sqlite", connect=[loopback_endpoint], api_key=KEY)) as c:
            assert wait_until(lambda: c.get("/readyz").json()["zenoh"] == "connected")
            time.sleep(0.3)  # the subscription reaches the API's session
            assert _change(c).json()["published"] is True
            assert wait_until(lambda: heard)
            put = ConfigChange.model_validate_json(heard[0])
            assert (put.site, put.changed_by, put.version) == (SITE, "J. Doe", DetectorConfig.model_validate(STRICTER).version())
            replies = [r.ok for r in worker.get(keys.detector_config(SITE), timeout=5.0) if r.ok is not None]
            assert [ConfigChange.model_validate_json(r.payload.to_bytes()).version for r in replies] == [put.version]
            assert [str(r.key_expr) for r in replies] == [keys.detector_config(SITE)]
            assert list(worker.get(keys.detector_config("other-site"), timeout=2.0)) == []
    finally:
        sub.undeclare()
        worker.close()
        hub.close()
