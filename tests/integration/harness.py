"""A hub in the test process and Trackside services as real child processes on loopback."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from collections import Counter
from pathlib import Path

import httpx
import zenoh

import interrogator_sim
from schemas.layout import hybrid_layout
from services.transport import zenoh_config
from tests.conftest import free_port

SCENARIOS = Path(interrogator_sim.__file__).with_name("scenarios")
FLAT_WHEEL = (3, "right")  # the defective wheel of every train in train_scenario()


def train_scenario(trains: int, gap_s: float, seed: int) -> dict:
    """``trains`` one-vehicle EMUs at 40 km/h, ``gap_s`` apart, each with a flat on axle 3 right."""
    base = json.loads((SCENARIOS / "e2e_single_flat.json").read_text())
    train = base["trains"][0]
    return {**base, "seed": seed, "quiet_after_s": 6.0,
            "trains": [{**train, "train_id": f"EMU-{i + 1}", "gap_before_s": 0.5 if i == 0 else gap_s}
                       for i in range(trains)]}



class Bus:
    """Hub (router session) plus named service processes; logs in ``tmp/logs/<name>.log``."""

    def __init__(self, tmp: Path, watch_verdicts: bool = True):
        """``watch_verdicts``: count verdict publications (a subscriber of the results keys
        besides the API, so the detectors cannot tell from matching when the API is down)."""
        self.tmp = Path(tmp)
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.hub = zenoh.open(zenoh_config("router", listen=[self.endpoint]))
        self.procs: dict[str, subprocess.Popen] = {}
        self.data_dir = self.tmp / "data"
        (self.tmp / "logs").mkdir(parents=True, exist_ok=True)
        self.api_port = free_port()
        self.seen: Counter[str] = Counter()
        self.starts: list[str] = []
        self.recorded: list[dict] = []
        self.metrics: dict[str, dict] = {}  # "<role>/<instance>" -> last published counters
        self._lock = threading.Lock()
        self._subs = [self.hub.declare_subscriber("trackside/*/passage/*/start", self._on_start),
                      self.hub.declare_subscriber("trackside/*/recording/*", self._on_recording),
                      self.hub.declare_subscriber("trackside/*/metrics/**", self._on_metrics)]
        if watch_verdicts:
            self._subs.append(self.hub.declare_subscriber("trackside/*/verdict/**", self._count))

    def _count(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.seen[str(sample.key_expr)] += 1

    def _on_start(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.starts.append(json.loads(sample.payload.to_bytes())["passage_id"])

    def _on_recording(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.recorded.append(json.loads(sample.payload.to_bytes()))

    def _on_metrics(self, sample: zenoh.Sample) -> None:
        role, instance = str(sample.key_expr).split("/")[3:5]  # trackside/<site>/metrics/<role>/<instance>
        with self._lock:
            self.metrics[f"{role}/{instance}"] = json.loads(sample.payload.to_bytes())["counters"]

    def counters(self, role: str, instance: str) -> dict:
        """The counters ``instance`` of ``role`` last published (every 5 s)."""
        with self._lock:
            return dict(self.metrics.get(f"{role}/{instance}", {}))

    def recording_index(self) -> list[dict]:
        """Every recording index message heard, in order."""
        with self._lock:
            return list(self.recorded)

    def verdict_publications(self) -> Counter[str]:
        with self._lock:
            return Counter({k: v for k, v in self.seen.items() if not k.endswith("listener-probe")})

    def passage_starts(self) -> list[str]:
        with self._lock:
            return list(self.starts)

    def layout_file(self, site: str) -> Path:
        path = self.tmp / f"layout-{site}.json"
        path.write_text(json.dumps(hybrid_layout(site=site)))
        return path

    def scenario_file(self, name: str, scenario: dict) -> Path:
        path = self.tmp / f"{name}.json"
        path.write_text(json.dumps(scenario))
        return path

    def start(self, name: str, *args: str) -> subprocess.Popen:
        log = open(self.tmp / "logs" / f"{name}.log", "ab")
        proc = subprocess.Popen([sys.executable, "-m", "services.cli", *args, "--connect", self.endpoint],
                                stdout=log, stderr=subprocess.STDOUT,
                                env={**os.environ, "TRACKSIDE_LOG_LEVEL": "INFO"})
        log.close()
        self.procs[name] = proc
        return proc

    def start_api(self) -> subprocess.Popen:
        return self.start("api", "api", "--data-dir", str(self.data_dir), "--port", str(self.api_port))

    def start_worker(self, name: str, layouts: list[Path], *extra: str) -> subprocess.Popen:
        args = ["detect", "--instance", name, "--data-dir", str(self.data_dir), *extra]
        for layout in layouts:
            args += ["--layout", str(layout)]
        return self.start(name, *args)

    def kill9(self, name: str) -> None:
        proc = self.procs.pop(name)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)

    def alive(self, name: str) -> bool:
        return name in self.procs and self.procs[name].poll() is None

    def log(self, name: str) -> str:
        return (self.tmp / "logs" / f"{name}.log").read_text(errors="replace")

    def api(self) -> httpx.Client:
        return httpx.Client(base_url=f"http://127.0.0.1:{self.api_port}", timeout=5)

    def close(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in self.procs.values():
            try:
                proc.wait(8)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for s in self._subs:
            s.undeclare()
        self.hub.close()


def stored_passages(http: httpx.Client, site: str) -> dict[str, dict]:
    """Passage id -> wheel report of every train the API has stored for ``site``."""
    try:
        trains = http.get("/api/v1/trains", params={"site": site}).json()
        return {t["passage_id"]: http.get(f"/api/v1/trains/{t['passage_id']}").json() for t in trains}
    except httpx.TransportError:
        return {}


def wheels_of(report: dict) -> list[tuple[int, str]]:
    """Wheels of a stored report (none while its verdicts are incomplete: the API says 409)."""
    return [(a["index"], w["side"]) for a in report.get("axles", []) for w in a["wheels"]]


def flagged_wheels(report: dict) -> set[tuple[int, str]]:
    return {(a["index"], w["side"]) for a in report.get("axles", []) for w in a["wheels"] if w["flat"]["detected"]}


def raw_coverage(path: Path) -> dict[str, tuple[int, int]]:
    """Per group of a recording: (frames recorded, frames missing between its first and last batch)."""
    from schemas import frames
    from services.recorder import read_messages
    spans: dict[str, list[tuple[int, int]]] = {}
    for m in read_messages(path, topics=["/raw/foot", "/raw/web"]):
        for batch in frames.decode_all(m.data, convert=False):
            spans.setdefault(batch.group, []).append((batch.first_sample_index, batch.frame_count))
    out = {}
    for group, items in spans.items():
        items.sort()
        got = sum(n for _i, n in items)
        out[group] = (got, items[-1][0] + items[-1][1] - items[0][0] - got)
    return out
