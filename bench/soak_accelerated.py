"""Accelerated soak: the simulator as fast as the chain lets it, through the whole live chain.

    .venv/bin/python bench/soak_accelerated.py [--traffic-s 3600] [--workers 2] [--speed X] [--max-wall-s 2400]

Runs a hub (in this process), the API, segmentation, ``--workers`` detector workers and the
simulator (endless demo scenario) as child processes on loopback, until the segmentation
has received ``--traffic-s`` seconds of foot frames, or ``--max-wall-s`` has passed (a hard
limit: the services are then stopped whatever the traffic).  Unpaced by default: the
simulator publishes as fast as the slowest subscriber's queue lets it (backpressure,
services/transport.py); ``--speed X`` paces it at X times real time instead.

Prints the traffic simulated, the wall time and the speed-up achieved; for every service
its peak RSS (VmHWM), CPU, passages seen/recorded, verdicts and queue drops; the frames
lost between the simulator and the segmentation; and whether every passage was recorded
exactly once.  Bounded memory means the peaks do not grow with the traffic (compare a run
with half the traffic).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import httpx
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.detect import REPLAY_ATTACHMENT  # noqa: E402
from services.transport import zenoh_config  # noqa: E402
from services.workers import live_detect_instances  # noqa: E402

FOOT_HZ = 5000.0
_HEAD = struct.Struct("<4sHHQqdIH")  # start of the trackside.frames/1 fixed header


def free_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FrameTally:
    """Frames per group seen on the raw keys, and the gaps in their sample indexes."""

    def __init__(self) -> None:
        self.first: dict[str, int] = {}
        self.next: dict[str, int] = {}
        self.received: dict[str, int] = {}
        self.gaps: dict[str, int] = {}
        self._lock = threading.Lock()

    def callback(self, sample) -> None:
        group = str(sample.key_expr).rsplit("/", 1)[1]
        _magic, _v, _hs, first, _t0, _rate, n, _s = _HEAD.unpack_from(sample.payload.to_bytes())
        with self._lock:
            self.first.setdefault(group, first)
            expected = self.next.get(group, first)
            if first != expected:
                self.gaps[group] = self.gaps.get(group, 0) + abs(first - expected)
            self.next[group] = max(expected, first + n)
            self.received[group] = self.received.get(group, 0) + n

    def sent(self, group: str) -> int:
        """Frames the simulator covered: the sample-index span seen."""
        with self._lock:
            return self.next.get(group, 0) - self.first.get(group, 0)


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
        self.recordings: Counter[str] = Counter()  # recording index messages per passage key
        self._lock = threading.Lock()
        self._subs = [self.hub.declare_subscriber("trackside/*/metrics/**", self._on_metrics),
                      self.hub.declare_subscriber("trackside/*/recording/*", self._on_recording)]

    def _on_metrics(self, sample: zenoh.Sample) -> None:
        msg = json.loads(sample.payload.to_bytes())
        with self._lock:
            self.counters[f"{msg['role']}/{msg['instance']}"] = msg["counters"]

    def _on_recording(self, sample: zenoh.Sample) -> None:
        if sample.attachment is not None and sample.attachment.to_bytes() == REPLAY_ATTACHMENT:
            return  # published again for a results subscriber that came back: not a second recording
        with self._lock:
            self.recordings[str(sample.key_expr)] += 1

    def counter(self, role: str, name: str) -> int:
        with self._lock:
            return sum(c.get(name, 0) for k, c in self.counters.items() if k.startswith(role + "/"))

    def instances(self, role: str) -> dict[str, dict]:
        """Last published counters of every instance of ``role``."""
        with self._lock:
            return {k.split("/", 1)[1]: dict(c) for k, c in sorted(self.counters.items()) if k.startswith(role + "/")}

    def start(self, name: str, *args: str) -> None:
        log = open(self.data_dir / f"{name}.log", "ab")
        self.procs[name] = subprocess.Popen([sys.executable, "-m", "services.cli", *args, "--connect", self.endpoint],
                                            stdout=log, stderr=subprocess.STDOUT,
                                            env={**os.environ, "TRACKSIDE_LOG_LEVEL": "INFO"})
        log.close()

    def sample_rss(self) -> None:
        """Peak RSS (VmHWM) and CPU time (user + system) of every running service."""
        for name, proc in self.procs.items():
            try:
                status = Path(f"/proc/{proc.pid}/status").read_text()
                stat = Path(f"/proc/{proc.pid}/stat").read_text()
            except OSError:
                continue
            hwm = next((int(line.split()[1]) for line in status.splitlines() if line.startswith("VmHWM:")), 0)
            self.peak_rss_kb[name] = max(self.peak_rss_kb.get(name, 0), hwm)  # 0: a zombie has no memory
            utime, stime = stat.rsplit(")", 1)[1].split()[11:13]  # fields 14 and 15 of proc(5)
            self.cpu_s[name] = (int(utime) + int(stime)) / os.sysconf("SC_CLK_TCK")

    def dead(self) -> list[str]:
        return [n for n, p in self.procs.items() if p.poll() is not None]

    def close(self) -> None:
        self.sample_rss()
        for proc in self.procs.values():
            proc.send_signal(signal.SIGTERM)
        for proc in self.procs.values():
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for s in self._subs:
            s.undeclare()
        self.hub.close()


def api_totals(port: int) -> dict[str, int]:
    """Passages the API stored and its store's rows per table (from /metrics)."""
    with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10) as http:
        trains = int(http.get("/api/v1/trains", params={"limit": 1}).headers.get("X-Total-Count", -1))
        text = http.get("/metrics").text
    rows = {m[1]: int(float(m[2])) for m in re.finditer(r'^trackside_store_rows\{table="(\w+)"\} (\S+)$', text, re.M)}
    dropped = re.search(r"^trackside_api_ingest_dropped_total(?:\{\})? (\S+)$", text, re.M)
    return {"passages": trains, **rows, "ingest_dropped": int(float(dropped[1])) if dropped else -1}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--traffic-s", type=float, default=3600.0, help="simulated seconds of traffic (default 1 h)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--speed", type=float, help="pace the simulator at this many simulated seconds per wall "
                                                "second (default: unpaced)")
    ap.add_argument("--max-wall-s", type=float, default=2400.0, help="stop after this long whatever the traffic")
    ap.add_argument("--keep-dir", type=Path, help="run in this folder and keep it (logs, recordings, store) "
                                                  "instead of a temporary one")
    args = ap.parse_args()
    pace = ["--speed", str(args.speed)] if args.speed else ["--as-fast-as-possible"]
    if args.keep_dir:
        args.keep_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="trackside-soak-") as tmp:
        data = args.keep_dir or Path(tmp)
        svc = Services(data)
        tally = FrameTally()
        raw_sub = svc.hub.declare_subscriber("trackside/*/raw/*", tally.callback)
        api_port = free_port()
        stored: dict[str, int] = {}
        try:
            svc.start("api", "api", "--data-dir", str(data), "--port", str(api_port))
            for i in range(args.workers):
                svc.start(f"detect-{i + 1}", "detect", "--data-dir", str(data), "--instance", f"soak-{i + 1}")
            svc.start("segment", "segment")
            while len(live_detect_instances(svc.hub)) < args.workers and not svc.dead():
                time.sleep(0.5)  # every worker sees the first passage's start
            svc.start("sim", "sim", *pace, "--wait-for", "segment", "--wait-for", "detect")
            t0 = time.monotonic()
            traffic_s = 0.0
            while time.monotonic() - t0 < args.max_wall_s and not svc.dead():
                time.sleep(5)
                svc.sample_rss()
                traffic_s = svc.counter("segment", "frames_foot") / FOOT_HZ
                print(f"  {time.monotonic() - t0:6.0f} s wall: {traffic_s:7.0f} s of traffic, "
                      f"{svc.counter('segment', 'passages')} passages", flush=True)
                if traffic_s >= args.traffic_s:
                    break
            wall_s = time.monotonic() - t0
            if svc.dead():
                print(f"service(s) exited early: {svc.dead()}", file=sys.stderr)
            svc.procs.pop("sim").terminate()
            time.sleep(15)  # the services drain their queues, finish the last passage, publish counters
            svc.sample_rss()
            stored = api_totals(api_port)
        finally:
            raw_sub.undeclare()
            svc.close()
        print(f"traffic simulated: {traffic_s:.0f} s ({traffic_s / 3600:.2f} h) in {wall_s:.0f} s wall: "
              f"{traffic_s / wall_s:.1f}x real time ({'unpaced' if not args.speed else f'paced at {args.speed:g}x'}), "
              f"{args.workers} detector worker(s)")
        for group in sorted(tally.received):
            sent, seg = tally.sent(group), svc.counter("segment", f"frames_{group}")
            print(f"  frames {group}: sent {sent}, segmentation received {seg} (lost {sent - seg}); "
                  f"gaps seen by the hub {tally.gaps.get(group, 0)}")
        seg = svc.counter
        print(f"  segment: {seg('segment', 'passages')} passages, {seg('segment', 'windows')} windows, "
              f"queue dropped {seg('segment', 'queue_dropped')}, refused {seg('segment', 'refused_batches')}")
        for instance, c in svc.instances("detect").items():
            print(f"  detect {instance}: seen {c.get('passages_claimed', 0)}, owned {c.get('passages_owned', 0)}, "
                  f"recorded with verdicts {c.get('passages_finished', 0)}, without {c.get('passages_incomplete', 0)}, "
                  f"finished twice {c.get('passages_finished_twice', 0)}; verdicts {c.get('verdicts', 0)}, "
                  f"alarms {c.get('alarms', 0)}; queue dropped {c.get('queue_dropped', 0)}")
        print(f"  api: stored {stored.get('passages')} passages, {stored.get('verdicts')} verdicts, "
              f"{stored.get('alarms')} alarms; ingest dropped {stored.get('ingest_dropped')}")
        twice = sum(n - 1 for n in svc.recordings.values() if n > 1)
        print(f"  recordings announced: {len(svc.recordings)} passages, {twice} announced more than once")
        print("peak RSS per service (VmHWM), CPU as a share of one core over the run:")
        for name, kb in sorted(svc.peak_rss_kb.items()):
            print(f"  {name:10s} {kb / 1024:7.1f} MiB  {svc.cpu_s.get(name, 0.0) / wall_s:5.0%}")


if __name__ == "__main__":
    main()
