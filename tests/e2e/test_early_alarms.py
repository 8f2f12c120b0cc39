"""A site that has seen trains before alarms while the defective train is still on the array,
and a replay of that passage, started from the learned state recorded in its file, agrees."""

import json
import os
import signal
import subprocess
import sys
import time

import httpx
import pytest
from mcap.reader import make_reader

from interrogator_sim import Simulator, load_scenario
from interrogator_sim.simulator import SimBlock
from pipeline.detect import DetectorConfig
from schemas.layout import default_layout
from services.offline import run_pipeline
from services.runtime import SOFTWARE_VERSION
from tests.conftest import free_port

pytestmark = pytest.mark.e2e

SCENARIO = {
    "schema": "trackside.scenario/1", "seed": 5, "quiet_before_s": 1.0, "quiet_after_s": 6.0,
    "trains": [{"consist": "emu8", "vehicles": 2, "speed_kmh": 60, "direction": "+x", "gap_before_s": 0.5,
                "train_id": "EMU-E2E-FLAT",
                "wheels": {"6/left": {"flats": [{"depth_mm": 0.25, "kind": "fresh", "position_deg": 0}]}}}],
}
# Two healthy 8-car trains: enough wheels for the site to have learned its ideal responses.
EARLIER_TRAFFIC = {
    "schema": "trackside.scenario/1", "seed": 6, "quiet_before_s": 12.0, "quiet_after_s": 4.0,
    "trains": [{"consist": "emu8", "speed_kmh": 50, "direction": "+x"},
               {"consist": "emu8", "speed_kmh": 70, "direction": "-x", "gap_before_s": 10}],
}


def _learned_site_state() -> dict:
    layout = default_layout()
    blocks = [(b.group, b.first_sample_index, b.t0_s, b.wavelengths_nm)
              for b in Simulator(load_scenario(EARLIER_TRAFFIC), layout).stream(1.0) if isinstance(b, SimBlock)]
    result = run_pipeline(layout, blocks, DetectorConfig(), SOFTWARE_VERSION)
    assert len(result.passages) == 2
    return result.site_state.to_json()


def _topic(path, topic):
    with open(path, "rb") as f:
        return [json.loads(m.data) for _s, _c, m in make_reader(f).iter_messages(topics=[topic])]


def test_a_site_with_history_alarms_before_it_has_left_and_replays_identically(tmp_path):
    scenario = tmp_path / "two_trains.json"
    scenario.write_text(json.dumps(SCENARIO))
    hub, port, data_dir = f"tcp/127.0.0.1:{free_port()}", free_port(), tmp_path / "data"
    (data_dir / "state").mkdir(parents=True)
    (data_dir / "state" / "demo-site.json").write_text(json.dumps(_learned_site_state()))
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--listen", hub, "--port", str(port),
                             "--data-dir", str(data_dir), "--scenario", str(scenario)],
                            env={**os.environ, "TRACKSIDE_LOG_LEVEL": "INFO"})
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=5) as http:
            deadline = time.monotonic() + 150
            trains = []
            while time.monotonic() < deadline and not trains:
                time.sleep(1)
                try:
                    trains = http.get("/api/v1/trains").json()
                except httpx.TransportError:
                    trains = []
            assert trains, "no passage in 150 s"
            time.sleep(2)
            alarms = http.get("/api/v1/alarms").json()
        assert {(a["axle_index"], a["side"]) for a in alarms} == {(6, "left")}
        [second] = sorted((data_dir / "recordings").rglob("*.mcap"))
        early_alarms = _topic(second, "/early/alarm")
        assert [(a["axle_index"], a["side"]) for a in early_alarms] == [(6, "left")]
        [passage] = _topic(second, "/passage")
        early = _topic(second, "/early/verdict")
        assert len(early) == 16 and all(v["polygon"]["status"] == "pending" for v in early)
        final = {(v["axle_index"], v["side"]): v for v in _topic(second, "/verdict")}
        assert all(final[(v["axle_index"], v["side"])]["flat"] == v["flat"] for v in early)
        replay = subprocess.run([sys.executable, "-m", "services.cli", "replay", str(second)],
                                capture_output=True, text=True, timeout=300)
        assert replay.returncode == 0 and "identical" in replay.stdout, replay.stdout + replay.stderr
        assert passage["axle_count"] == 8
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=10)
