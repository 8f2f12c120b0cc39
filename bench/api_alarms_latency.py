"""GET /api/v1/alarms latency at a fixed request rate with 100k alarms stored.

The API runs in its own process (uvicorn on 127.0.0.1, as in production); this process
sends requests open-loop at a fixed rate (each at its scheduled time, whether or not the
previous ones have been answered) and measures latency from the scheduled time, so a
stalled server cannot hide its queueing.  Bounded: ``--requests`` at ``--rate`` per second,
and a hard stop at ``--max-seconds``.

    .venv/bin/python bench/api_alarms_latency.py [--alarms 100000] [--rate 200] [--requests 2000]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import resource
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from urllib.parse import urlencode

import httpx
import numpy as np

from schemas.messages import ALARM_TIERS
from services.api.store import Store

QUERIES = {
    "newest page": {"limit": 100},
    "worst first": {"sort": "worst", "limit": 100},
    "site+severity": {"site": "site-3", "severity": "urgent", "limit": 50},
    "vehicle": {"vehicle": "T17-7"},
    "deep page": {"limit": 100, "offset": 50_000},
    "time window": {"since": 1_797_000_000 + 40_000, "until": 1_797_000_000 + 60_000, "state": "open"},
}


def fill(store: Store, n: int, seed: int = 7) -> None:
    """``n`` alarms over 10 sites, ~3 days, 500 vehicles, bulk-inserted in one transaction."""
    rng = np.random.default_rng(seed)
    t = 1_797_000_000 + np.sort(rng.uniform(0, 250_000, n))
    tiers = rng.choice([1, 2, 3], n, p=[0.6, 0.3, 0.1])
    rows = []
    for i in range(n):
        pid = f"site-{i % 10}/p{i // 8:06d}"
        axle, side = i % 8 // 2 + 1, ("left", "right")[i % 2]
        tier = ALARM_TIERS[tiers[i]]
        rows.append((f"{pid}/{axle}/{side}", pid, f"site-{i % 10}", axle, side, tier, int(tiers[i]), float(t[i]),
                     "flat", tier, f"T{i % 50}-{i % 10}", axle, "acknowledged" if i % 5 == 0 else "open"))
    with store.conn() as c:
        c.executemany("INSERT INTO alarms (alarm_id, passage_id, site, axle_index, side, tier, tier_rank, t_s, "
                      "reason, detector_tier, vehicle, axle_in_vehicle, state) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)", rows)


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Connection:
    """One keep-alive HTTP/1.1 connection.  Hand-written on asyncio streams because httpx
    spends about twice the server's CPU per request, which on a shared 2-core machine would
    measure the load generator instead of the API."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter):
        self.reader, self.writer = reader, writer

    @classmethod
    async def open(cls, port: int) -> Connection:
        return cls(*await asyncio.open_connection("127.0.0.1", port))

    async def get(self, target: str) -> int:
        self.writer.write(f"GET {target} HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n".encode())
        head = await self.reader.readuntil(b"\r\n\r\n")
        status = int(head.split(b" ", 2)[1])
        length = next(int(line.split(b":", 1)[1]) for line in head.lower().split(b"\r\n")
                      if line.startswith(b"content-length:"))
        await self.reader.readexactly(length)
        return status

    def close(self) -> None:
        self.writer.close()


async def load(port: int, rate: float, requests: int, max_seconds: float, connections: int = 32) -> dict:
    names = list(QUERIES)
    targets = {n: "/api/v1/alarms?" + urlencode(QUERIES[n]) for n in names}
    latencies: dict[str, list[float]] = {n: [] for n in names}
    errors: list[str] = []
    idle: asyncio.Queue[Connection] = asyncio.Queue()
    for _ in range(connections):
        idle.put_nowait(await Connection.open(port))
    t0 = time.perf_counter() + 0.2

    async def one(i: int) -> None:
        scheduled = t0 + i / rate
        await asyncio.sleep(max(0.0, scheduled - time.perf_counter()))
        name = names[i % len(names)]
        conn = await idle.get()
        try:
            status = await conn.get(targets[name])
            if status != 200:
                errors.append(f"{name}: HTTP {status}")
            idle.put_nowait(conn)
        except (OSError, asyncio.IncompleteReadError, ValueError) as err:
            errors.append(f"{name}: {type(err).__name__}")
            conn.close()
            idle.put_nowait(await Connection.open(port))
        latencies[name].append(time.perf_counter() - scheduled)

    await asyncio.wait_for(asyncio.gather(*(one(i) for i in range(requests))), timeout=max_seconds)
    elapsed = time.perf_counter() - t0
    while not idle.empty():
        idle.get_nowait().close()
    return {"latencies": latencies, "errors": errors, "elapsed": elapsed}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--alarms", type=int, default=100_000)
    ap.add_argument("--rate", type=float, default=200.0, help="requests per second")
    ap.add_argument("--requests", type=int, default=2000)
    ap.add_argument("--max-seconds", type=float, default=60.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "trackside.sqlite"
        t = time.perf_counter()
        fill(Store(path), args.alarms)
        print(f"stored {args.alarms} alarms in {time.perf_counter() - t:.1f} s; load average before the run "
              f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (the figures only mean something well below that)")
        port = free_port()
        server = subprocess.Popen(
            [sys.executable, "-c", "import sys, uvicorn; from services.api.app import create_app; "
             f"uvicorn.run(create_app(sys.argv[1]), host='127.0.0.1', port={port}, log_level='warning')", str(path)],
            cwd=Path(__file__).resolve().parents[1])
        try:
            base = f"http://127.0.0.1:{port}"
            deadline = time.monotonic() + 20
            while True:
                try:
                    if httpx.get(base + "/healthz", timeout=1).status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                if time.monotonic() > deadline:
                    raise SystemExit("API did not start")
                time.sleep(0.1)
            for params in QUERIES.values():  # warm the page cache, as a running service would be
                httpx.get(base + "/api/v1/alarms", params=params, timeout=10)
            server_cpu0 = cpu_seconds(server.pid)
            client_cpu0 = resource.getrusage(resource.RUSAGE_SELF)
            result = asyncio.run(load(port, args.rate, args.requests, args.max_seconds))
            server_cpu = cpu_seconds(server.pid) - server_cpu0
            client_end = resource.getrusage(resource.RUSAGE_SELF)
            client_cpu = (client_end.ru_utime - client_cpu0.ru_utime) + (client_end.ru_stime - client_cpu0.ru_stime)
        finally:
            server.terminate()
            server.wait(timeout=10)
    errors, elapsed, result = result["errors"], result["elapsed"], result["latencies"]
    everything = np.concatenate([np.array(v) for v in result.values()]) * 1e3
    print(f"{args.requests} requests at {args.rate:.0f}/s offered, {args.requests / elapsed:.0f}/s achieved, "
          f"{len(errors)} errors {sorted(set(errors))[:5]}")
    print(f"server CPU {1e3 * server_cpu / args.requests:.2f} ms per request (one core serves at most "
          f"{args.requests / server_cpu:.0f}/s); load generator CPU {1e3 * client_cpu / args.requests:.2f} ms per "
          f"request; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"{'query':<16}{'n':>6}{'p50 ms':>9}{'p90 ms':>9}{'p99 ms':>9}{'max ms':>9}")
    for name, values in [*result.items(), ("ALL", everything / 1e3)]:
        ms = np.array(values) * 1e3
        print(f"{name:<16}{ms.size:>6}{np.percentile(ms, 50):>9.1f}{np.percentile(ms, 90):>9.1f}"
              f"{np.percentile(ms, 99):>9.1f}{ms.max():>9.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
