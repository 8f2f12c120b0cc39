"""Frame loss at the paced live rate: 5 kHz x 42 foot + 1 kHz x 24 web gratings (66 channels).

    .venv/bin/python bench/paced_rate.py [--duration-s 600] [--workers 2]

Runs the hub (in this process), segmentation, ``--workers`` detector workers, the API and
the simulator paced in real time (endless demo scenario) for ``--duration-s``, with a raw
subscriber in this process.  Sent frames are the sample-index span the simulator covered;
prints, per group, frames sent, frames received by this subscriber and by the
segmentation, the gaps, and the frames the services dropped at their queues.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from soak_accelerated import FrameTally, Services, free_port  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=600.0)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="trackside-paced-") as tmp:
        data = Path(tmp)
        svc = Services(data)
        tally = FrameTally()
        sub = svc.hub.declare_subscriber("trackside/*/raw/*", tally.callback)
        try:
            svc.start("api", "api", "--data-dir", str(data), "--port", str(free_port()))
            for i in range(args.workers):
                svc.start(f"detect-{i + 1}", "detect", "--data-dir", str(data), "--instance", f"paced-{i + 1}")
            svc.start("segment", "segment")
            svc.start("sim", "sim", "--wait-for", "segment", "--wait-for", "detect")
            t0 = time.monotonic()
            while time.monotonic() - t0 < args.duration_s:
                time.sleep(min(30.0, args.duration_s - (time.monotonic() - t0) + 0.01))
                svc.sample_rss()
                print(f"  {time.monotonic() - t0:5.0f} s: received {dict(tally.received)}, "
                      f"passages {svc.counter('segment', 'passages')}", flush=True)
            svc.procs["sim"].terminate()
            svc.procs["sim"].wait(10)
            time.sleep(7)  # the services drain their queues and publish a last counter snapshot
        finally:
            sub.undeclare()
            svc.close()
        print(f"paced run of {args.duration_s:.0f} s, {args.workers} detector worker(s), "
              f"{svc.counter('segment', 'passages')} passages")
        for group in sorted(tally.received):
            sent = tally.sent(group)
            seg = svc.counter("segment", f"frames_{group}")
            print(f"  {group}: sent {sent} frames; bench subscriber received {tally.received[group]} "
                  f"(lost {sent - tally.received[group]}, gaps {tally.gaps.get(group, 0)}); "
                  f"segmentation received {seg} (lost {sent - seg})")
        print(f"  dropped at service queues: segment {svc.counter('segment', 'queue_dropped')}, "
              f"detect {svc.counter('detect', 'queue_dropped')}")
        print("peak RSS per service (VmHWM): " + ", ".join(
            f"{n} {kb / 1024:.0f} MiB" for n, kb in sorted(svc.peak_rss_kb.items())))
        print("CPU per service, share of one core over the run: " + ", ".join(
            f"{n} {cpu / args.duration_s:.0%}" for n, cpu in sorted(svc.cpu_s.items())))


if __name__ == "__main__":
    main()
