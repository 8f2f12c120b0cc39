"""Alarm latency on /events: from a defective wheel (and the train's last axle) leaving the
array to the first alarm event a control room receives.

Issue 8 asks for an alarm visible on ``GET /api/v1/events`` within 0.5 s of the last axle
leaving the array.  This runs the whole live chain (``trackside up``: hub, simulator paced
in real time, segmenter, one detector worker, API) on free loopback ports with a scenario of
short defective trains at a few speeds, each with a flat on a wheel of its LAST axle and one
on a MIDDLE axle.  It listens to the event stream (server-sent events, resumed with
Last-Event-ID) and to the simulator's ground truth (``trackside/<site>/truth/**``: when each
axle passes the middle of the array, at what speed), and prints per train:

* per defective wheel, the first ``alarm``/``escalation`` event for that wheel minus the time
  its axle passed the last grating;
* the first alarm event of the train minus the time the train's last axle passed the last
  grating (negative: the alarm came while the train was still on the array);
* beside each, the same for the wheel's first alarm and its first verdict as they appeared on
  the bus (``trackside/<site>/alarm/**``, ``verdict/**``: what the detector worker published,
  before the API), so a late alarm can be placed in the worker or in the API;

then median and max over trains.  Both clocks are this machine's: the simulator stamps frames
with Unix time from its start, the event arrival is ``time.time()`` here.

The site is warmed up first as one in service would be: ``--warm-trains`` healthy trains run
through the offline pipeline (the same code) to learn the site's detector state, which the
worker loads from its data directory; a site that has seen no train judges its first trains
only when they have left.  At the end it prints the worker's own figure, from the receipt of
the message that decided a wheel to its early verdict's publication (``/metrics``).

Bounded: the chain is stopped (SIGINT, then kill) after every train's truth and alarms are in,
or after ``--timeout-s``.  Loopback only.

    .venv/bin/python bench/events_latency.py [--speeds 40 80 120] [--vehicles 2] [--warm-trains 2] [--timeout-s 240]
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
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

from interrogator_sim import Simulator, SimBlock, load_scenario
from interrogator_sim.consists import CONSISTS
from pipeline.detect import DetectorConfig
from schemas import keys
from schemas.layout import default_layout
from schemas.truth import PassageTruth
from services.offline import run_pipeline
from services.runtime import SOFTWARE_VERSION
from services.transport import open_session

sys.path.insert(0, str(Path(__file__).resolve().parent))
from soak_accelerated import free_port  # noqa: E402  (the benches' one loopback-port helper)

CONSIST = "emu8"
FLAT = {"depth_mm": 0.3, "kind": "fresh", "position_deg": 0}
ALARM_EVENTS = ("alarm", "escalation")


def scenario(speeds: list[float], vehicles: int, gap_s: float) -> tuple[dict, list[tuple[int, str]]]:
    """Trains at ``speeds``, each with a flat on the last axle (left) and a middle axle (right)."""
    n_axles = len(CONSISTS[CONSIST].truncated(vehicles).axle_offsets_m())
    defective = [(n_axles, "left"), (n_axles // 2, "right")]
    trains = [{"consist": CONSIST, "vehicles": vehicles, "speed_kmh": v, "direction": "+x",
               "gap_before_s": 2.0 if i == 0 else gap_s, "train_id": f"BENCH-{i + 1}",
               "wheels": {f"{a}/{s}": {"flats": [FLAT]} for a, s in defective}}
              for i, v in enumerate(speeds)]
    return ({"schema": "trackside.scenario/1", "seed": 11, "quiet_before_s": 1.0, "quiet_after_s": 30.0,
             "trains": trains}, defective)


def learned_site_state(trains: int) -> dict:
    """The site state after ``trains`` healthy 8-car trains at 50-70 km/h (offline pipeline)."""
    layout = default_layout()
    warm = {"schema": "trackside.scenario/1", "seed": 6, "quiet_before_s": 12.0, "quiet_after_s": 4.0,
            "trains": [{"consist": CONSIST, "speed_kmh": 50 + 20 * (i % 2), "direction": "+x",
                        "gap_before_s": 10} for i in range(trains)]}
    blocks = [(b.group, b.first_sample_index, b.t0_s, b.wavelengths_nm)
              for b in Simulator(load_scenario(warm), layout).stream(1.0) if isinstance(b, SimBlock)]
    return run_pipeline(layout, blocks, DetectorConfig(), SOFTWARE_VERSION).site_state.to_json()


@dataclass
class Seen:
    """What arrived, with this machine's arrival time (Unix s)."""

    truths: list[PassageTruth] = field(default_factory=list)  # times shifted to Unix s
    on_bus: dict[tuple[str, str, int, str], float] = field(default_factory=dict)  # (stage, pid, axle, side) -> first
    alarm_events: list[tuple[float, str, dict]] = field(default_factory=list)  # (arrival, kind, alarm row)
    lock: threading.Lock = field(default_factory=threading.Lock)


def listen_bus(hub: str, seen: Seen):
    """Subscribe to every site's ground truth, alarms and verdicts; returns the session (close it at the end)."""
    session = open_session("client", connect=[hub])

    def on_result(sample) -> None:
        arrived = time.time()
        msg = json.loads(sample.payload.to_bytes())
        wheel = (str(sample.key_expr).split("/")[2], msg["passage_id"], msg["axle_index"], msg["side"])
        with seen.lock:
            seen.on_bus.setdefault(wheel, arrived)

    def on_truth(sample) -> None:
        msg = json.loads(sample.payload.to_bytes())
        truth = PassageTruth.model_validate(msg["truth"])
        offset = msg["clock_offset_s"]
        shifted = truth.model_copy(update={
            "t_first_axle_s": truth.t_first_axle_s + offset, "t_last_axle_s": truth.t_last_axle_s + offset,
            "axles": [a.model_copy(update={"t_s": a.t_s + offset}) for a in truth.axles]})
        with seen.lock:
            seen.truths.append(shifted)

    session.declare_subscriber(keys.all_sites("truth"), on_truth)
    for stage in ("alarm", "verdict"):
        session.declare_subscriber(keys.all_sites(stage), on_result)
    return session


def listen_events(base: str, seen: Seen, stop: threading.Event) -> None:
    """Read /events until ``stop``, reconnecting with Last-Event-ID when a stream ends."""
    last_id = None
    with httpx.Client(base_url=base, timeout=httpx.Timeout(5.0, read=30.0)) as http:
        while not stop.is_set():
            headers = {"Last-Event-ID": last_id} if last_id else {}
            try:
                with http.stream("GET", "/api/v1/events", headers=headers) as r:
                    current: dict[str, str] = {}
                    for line in r.iter_lines():
                        if stop.is_set():
                            return
                        if line == "":
                            if current.get("event") in ALARM_EVENTS and "data" in current:
                                with seen.lock:
                                    seen.alarm_events.append((time.time(), current["event"],
                                                              json.loads(current["data"])))
                            last_id = current.get("id", last_id)
                            current = {}
                        elif not line.startswith(":"):
                            name, _, value = line.partition(":")
                            current[name] = value[1:] if value.startswith(" ") else value
            except httpx.TransportError:
                stop.wait(0.2)  # the API is not up yet, or restarting the stream


def leaves_array_s(truth: PassageTruth, axle_index: int) -> float:
    """When an axle passes the last grating in its direction of travel (Unix s)."""
    layout = default_layout()
    xs = [s.x_m for s in layout.sensors]
    x_mid = float(np.mean([s.x_m for s in layout.sensors if s.mount == "foot"]))
    axle = truth.axles[axle_index - 1]
    ahead_m = max(xs) - x_mid if truth.direction == "+x" else x_mid - min(xs)
    return axle.t_s + ahead_m / (axle.speed_kmh / 3.6)


def train_of(row: dict, truths: list[PassageTruth]) -> PassageTruth | None:
    """The truth whose axle passed the middle when the alarm's axle did (within 0.5 s)."""
    for truth in truths:
        if row["axle_index"] <= len(truth.axles) and \
                abs(truth.axles[row["axle_index"] - 1].t_s - row["t_s"]) < 0.5:
            return truth
    return None


def _since(t: float | None, left_s: float) -> str:
    return "-" if t is None else f"{t - left_s:+.3f}"


def report(seen: Seen, defective: list[tuple[int, str]]) -> None:
    with seen.lock:
        truths = sorted(seen.truths, key=lambda t: t.t_first_axle_s)
        events = list(seen.alarm_events)
        on_bus = dict(seen.on_bus)
    after_wheel: list[float] = []
    after_last: list[float] = []
    print("seconds after the wheel's axle left the array (last grating):")
    print(f"{'train':>8} {'km/h':>6} {'wheel':>9} {'alarm on /events':>17} {'alarm on bus':>13} {'verdict on bus':>15}")
    for truth in truths:
        mine = [(t, kind, row) for t, kind, row in events if train_of(row, truths) is truth]
        pid = next((row["passage_id"] for _, _, row in mine), None)
        speed = truth.axles[0].speed_kmh
        for axle, side in defective:
            firsts = [t for t, _, row in mine if (row["axle_index"], row["side"]) == (axle, side)]
            left_s = leaves_array_s(truth, axle)
            if firsts:
                after_wheel.append(min(firsts) - left_s)
            print(f"{truth.train_id or truth.train_index:>8} {speed:6.1f} {f'{axle}/{side}':>9} "
                  f"{_since(min(firsts) if firsts else None, left_s):>17} "
                  f"{_since(on_bus.get(('alarm', pid, axle, side)), left_s):>13} "
                  f"{_since(on_bus.get(('verdict', pid, axle, side)), left_s):>15}")
        last_left = leaves_array_s(truth, len(truth.axles))
        if mine:
            lat = min(t for t, _, _ in mine) - last_left
            after_last.append(lat)
            wrong = sorted({(r["axle_index"], r["side"]) for _, _, r in mine} - set(defective))
            print(f"{'':>8} {'':>6} {'train':>9} {'first alarm event after the last axle left: ':>44}"
                  f"{lat:+.3f} s  ({len(mine)} alarm events{', other wheels ' + str(wrong) if wrong else ''})")
        else:
            print(f"{'':>8} {'':>6} {'train':>9} {'no alarm event for this train':>44}")
    for name, values in (("after the defective wheel left", after_wheel), ("after the last axle left", after_last)):
        if values:
            print(f"latency {name}: median {np.median(values):+.3f} s, max {np.max(values):+.3f} s "
                  f"over {len(values)}")
    print(f"target (issue 8): alarm on /events within 0.5 s of the last axle leaving the array; "
          f"load average {os.getloadavg()[0]:.1f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--speeds", type=float, nargs="+", default=[40.0, 80.0, 120.0])
    ap.add_argument("--vehicles", type=int, default=2, help="emu8 vehicles per train (4 axles each)")
    ap.add_argument("--gap-s", type=float, default=10.0, help="quiet track between trains")
    ap.add_argument("--timeout-s", type=float, default=240.0, help="hard stop of the whole run")
    ap.add_argument("--warm-trains", type=int, default=2,
                    help="healthy 8-car trains the site has learned from before the run (0: a new site)")
    args = ap.parse_args()
    data, defective = scenario(args.speeds, args.vehicles, args.gap_s)
    with tempfile.TemporaryDirectory(prefix="events-latency-") as tmp:
        if args.warm_trains:
            (Path(tmp) / "data" / "state").mkdir(parents=True)
            (Path(tmp) / "data" / "state" / "demo-site.json").write_text(
                json.dumps(learned_site_state(args.warm_trains)))
        scenario_file = Path(tmp) / "scenario.json"
        scenario_file.write_text(json.dumps(data))
        hub, port = f"tcp/127.0.0.1:{free_port()}", free_port()
        base = f"http://127.0.0.1:{port}"
        chain = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--listen", hub, "--port", str(port),
                                  "--data-dir", str(Path(tmp) / "data"), "--scenario", str(scenario_file)],
                                 cwd=Path(__file__).resolve().parents[1], stdout=subprocess.DEVNULL,
                                 stderr=subprocess.DEVNULL)
        seen, stop = Seen(), threading.Event()
        reader = threading.Thread(target=listen_events, args=(base, seen, stop), daemon=True)
        reader.start()
        truth_session = listen_bus(hub, seen)
        t0 = time.monotonic()
        try:
            while time.monotonic() - t0 < args.timeout_s:
                with seen.lock:
                    trains_done = len(seen.truths)
                    wheels = {(r["passage_id"], r["axle_index"], r["side"]) for _, _, r in seen.alarm_events}
                if trains_done == len(args.speeds) and len(wheels) >= len(args.speeds) * len(defective):
                    time.sleep(3.0)  # late escalations of the last train
                    break
                if chain.poll() is not None:
                    print(f"the chain exited early with status {chain.returncode}")
                    break
                time.sleep(0.5)
            else:
                print(f"stopped after --timeout-s {args.timeout_s:g} s; reporting what arrived")
            try:
                metrics = httpx.get(f"{base}/metrics", timeout=5).text
                worker = [line for line in metrics.splitlines()
                          if "early_verdict" in line and not line.startswith("#")]
            except httpx.HTTPError:
                worker = []
        finally:
            stop.set()
            truth_session.close()
            chain.send_signal(signal.SIGINT)
            try:
                chain.wait(timeout=10)
            except subprocess.TimeoutExpired:
                chain.kill()
                chain.wait()
            reader.join(timeout=10)
        print(f"run took {time.monotonic() - t0:.0f} s")
        report(seen, defective)
        print("detector worker, receipt of the deciding message to the early verdict's publication:")
        print("\n".join(f"  {line}" for line in worker) or "  (no early verdicts reported)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
