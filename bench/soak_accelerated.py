"""Accelerated soak: the simulator as fast as the chain keeps up, through the whole live chain.

    .venv/bin/python bench/soak_accelerated.py [--traffic-s 3600] [--speed 3] [--workers 2] [--max-wall-s 1800]

Runs a hub (in this process), the API, segmentation, ``--workers`` detector workers and the
simulator (endless demo scenario, paced at ``--speed`` times real time: unpaced, the
simulator outruns the services' bounded queues, which then drop and count) as child
processes on loopback, until the segmentation has received ``--traffic-s`` seconds of foot frames (or
``--max-wall-s`` passed).  Prints the traffic simulated, the wall time, passages and
verdicts, every service's dropped and refused counters, and the peak RSS of every service
(VmHWM): bounded memory means the peak does not grow with the traffic (compare a run with
half the traffic).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.transport import zenoh_config  # noqa: E402


def free_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Services:
    """A hub in this process and named Trackside services as child processes."""

    def __init__(self, data_dir: Path):
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.hub = zenoh.open(zenoh_config("router", listen=[self.endpoint]))
        self.data_dir = data_dir
        self.procs: dict[str, subprocess.Popen] = {}
        self.peak_rss_kb: dict[str, int] = {}
        self.cpu_s: dict[str, float] = {}
        self.counters: dict[str, dict] = {}
        self._lock = threading.Lock()
        self._metrics = self.hub.declare_subscriber("trackside/*/metrics/**", self._on_metrics)

    def _on_metrics(self, sample: zenoh.Sample) -> None:
        msg = json.loads(sample.payload.to_bytes())
        with self._lock:
            self.counters[f"{msg['role']}/{msg['instance']}"] = msg["counters"]

    def counter(self, role: str, name: str) -> int:
        with self._lock:
            return sum(c.get(name, 0) for k, c in self.counters.items() if k.startswith(role + "/"))

    def start(self, name: str, *args: str) -> None:
        log = open(self.data_dir / f"{name}.log", "ab")
        self.procs[name] = subprocess.Popen([sys.executable, "-m", "services.cli", *args, "--connect", self.endpoint],
                                            stdout=log, stderr=subprocess.STDOUT,
                                            env={**os.environ, "TRACKSIDE_LOG_LEVEL": "WARNING"})
        log.close()

    def sample_rss(self) -> None:
        """Peak RSS (VmHWM) and CPU time (user + system) of every running service."""
        for name, proc in self.procs.items():
            try:
                status = Path(f"/proc/{proc.pid}/status").read_text()
                stat = Path(f"/proc/{proc.pid}/stat").read_text()
            except OSError:
                continue
            hwm = next(int(line.split()[1]) for line in status.splitlines() if line.startswith("VmHWM:"))
            self.peak_rss_kb[name] = max(self.peak_rss_kb.get(name, 0), hwm)
            utime, stime = stat.rsplit(")", 1)[1].split()[11:13]  # fields 14 and 15 of proc(5)
            self.cpu_s[name] = (int(utime) + int(stime)) / os.sysconf("SC_CLK_TCK")

    def close(self) -> None:
        self.sample_rss()
        for proc in self.procs.values():
            proc.send_signal(signal.SIGTERM)
        for proc in self.procs.values():
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
        self._metrics.undeclare()
        self.hub.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--traffic-s", type=float, default=3600.0, help="simulated seconds of traffic (default 1 h)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--speed", type=float, default=3.0, help="simulated seconds per wall second")
    ap.add_argument("--max-wall-s", type=float, default=1800.0, help="stop after this long whatever the traffic")
    args = ap.parse_args()
    foot_hz = 5000.0
    with tempfile.TemporaryDirectory(prefix="trackside-soak-") as tmp:
        data = Path(tmp)
        svc = Services(data)
        try:
            svc.start("api", "api", "--data-dir", str(data), "--port", str(free_port()))
            for i in range(args.workers):
                svc.start(f"detect-{i + 1}", "detect", "--data-dir", str(data), "--instance", f"soak-{i + 1}")
            svc.start("segment", "segment")
            svc.start("sim", "sim", "--speed", str(args.speed), "--wait-for", "segment", "--wait-for", "detect")
            t0 = time.monotonic()
            traffic_s = 0.0
            while time.monotonic() - t0 < args.max_wall_s:
                time.sleep(5)
                svc.sample_rss()
                traffic_s = svc.counter("segment", "frames_foot") / foot_hz
                dead = [n for n, p in svc.procs.items() if p.poll() is not None]
                if dead:
                    print(f"service(s) exited: {dead}", file=sys.stderr)
                    break
                print(f"  {time.monotonic() - t0:6.0f} s wall: {traffic_s:7.0f} s of traffic, "
                      f"{svc.counter('segment', 'passages')} passages", flush=True)
                if traffic_s >= args.traffic_s:
                    break
            wall_s = time.monotonic() - t0
            time.sleep(6)  # last counter snapshots
        finally:
            svc.close()
        print(f"traffic simulated: {traffic_s:.0f} s ({traffic_s / 3600:.2f} h) in {wall_s:.0f} s wall "
              f"({traffic_s / wall_s:.1f}x real time), {args.workers} detector worker(s)")
        print(f"passages: segmented {svc.counter('segment', 'passages')}, finished "
              f"{svc.counter('detect', 'passages_finished')}, incomplete {svc.counter('detect', 'passages_incomplete')}; "
              f"verdicts {svc.counter('detect', 'verdicts')}, alarms {svc.counter('detect', 'alarms')}")
        print(f"dropped at queues: segment {svc.counter('segment', 'queue_dropped')}, "
              f"detect {svc.counter('detect', 'queue_dropped')}; refused raw: segment "
              f"{svc.counter('segment', 'refused_batches')}, detect {svc.counter('detect', 'refused_raw')}")
        print("peak RSS per service (VmHWM), CPU as a share of one core over the run:")
        for name, kb in sorted(svc.peak_rss_kb.items()):
            print(f"  {name:10s} {kb / 1024:7.1f} MiB  {svc.cpu_s.get(name, 0.0) / wall_s:5.0%}")


if __name__ == "__main__":
    main()
