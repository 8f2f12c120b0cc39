"""The whole live chain as a user runs it: `trackside up` on loopback, one defective wheel."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from mcap.reader import make_reader

import interrogator_sim
from tests.conftest import free_port

pytestmark = pytest.mark.e2e

SCENARIO = Path(interrogator_sim.__file__).with_name("scenarios") / "e2e_single_flat.json"


def _processes_mentioning(marker: str) -> list[int]:
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                cmdline = (entry / "cmdline").read_bytes().decode(errors="replace")
            except OSError:
                continue
            if marker in cmdline:
                pids.append(int(entry.name))
    return pids


def _assert_foxglove_readable(path: Path) -> None:
    """What Foxglove needs of JSON channels: a jsonschema schema of type object, and
    messages that are JSON objects whose fields have the declared types."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        for channel in summary.channels.values():
            if channel.message_encoding != "json":
                assert channel.topic.startswith("/raw/")
                continue
            schema = summary.schemas[channel.schema_id]
            assert schema.encoding == "jsonschema"
            assert json.loads(schema.data)["type"] == "object"
        for _schema, channel, message in reader.iter_messages(topics=["/strain/foot", "/verdict", "/alarm"]):
            data = json.loads(message.data)
            assert isinstance(data, dict)
            if channel.topic.startswith("/strain/"):
                assert all(v is None or isinstance(v, (int, float)) for v in data.values())


def _defective_wheels(scenario: dict) -> set[tuple[int, str]]:
    wheels = set()
    for spec_key, spec in scenario["trains"][0].get("wheels", {}).items():
        if spec.get("flats"):
            axle, side = spec_key.split("/")
            wheels.add((int(axle), side))
    return wheels


def test_up_alarms_exactly_the_flat_wheel_records_mcap_and_stops_cleanly(tmp_path):
    hub = f"tcp/127.0.0.1:{free_port()}"
    port = free_port()
    data_dir = tmp_path / "data"
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "up", "--listen", hub, "--port", str(port),
         "--data-dir", str(data_dir), "--scenario", str(SCENARIO)],
        env={**os.environ, "TRACKSIDE_LOG_LEVEL": "INFO"})
    expected = _defective_wheels(json.loads(SCENARIO.read_text()))
    assert expected, "the e2e scenario must have a defective wheel"
    try:
        alarms = []
        deadline = time.monotonic() + 120
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=5) as http:
            while time.monotonic() < deadline:
                try:
                    alarms = http.get("/api/v1/alarms").json()
                except httpx.TransportError:
                    alarms = []
                if alarms:
                    break
                time.sleep(1)
            assert alarms, "no alarm within 120 s"
            time.sleep(2)  # every verdict of the passage has been stored by now
            alarms = http.get("/api/v1/alarms").json()
            assert {(a["axle_index"], a["side"]) for a in alarms} == expected
            trains = http.get("/api/v1/trains").json()
            assert len(trains) == 1
            report = http.get(f"/api/v1/trains/{trains[0]['passage_id']}").json()
            assert report["axle_count"] == 4
            flagged = {(a["index"], w["side"]) for a in report["axles"] for w in a["wheels"] if w["flat"]["detected"]}
            assert flagged == expected
            assert http.get("/api/v1/trains/no-such-site/2000-01-01T00:00:00.000Z").status_code == 404
            assert http.get("/api/v1/alarms", params={"limit": 0}).status_code == 422
        [recording] = list((data_dir / "recordings").rglob("*.mcap"))
        with open(recording, "rb") as f:
            reader = make_reader(f)
            topics = {c.topic for c in reader.get_summary().channels.values()}
            assert {"/raw/foot", "/raw/web", "/verdict", "/passage"} <= topics
            verdicts = [json.loads(m.data) for _s, _c, m in reader.iter_messages(topics=["/verdict"])]
        assert len(verdicts) == 8
        replay = subprocess.run([sys.executable, "-m", "services.cli", "replay", str(recording)],
                                capture_output=True, text=True, timeout=300)
        assert replay.returncode == 0, replay.stdout + replay.stderr
        assert "identical" in replay.stdout
        _assert_foxglove_readable(recording)
    finally:
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=8)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
        stop_s = time.monotonic() - t0
    assert stop_s < 5, f"stopping took {stop_s:.1f} s"
    time.sleep(0.3)
    assert _processes_mentioning(hub) == [], "orphan processes left behind"
    assert not list(data_dir.rglob("*.part")), "an MCAP file was left unfinished"
