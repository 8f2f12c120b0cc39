"""Recorder CPU and file size at the full live rate (5 kHz x 42 foot + 1 kHz x 24 web).

    .venv/bin/python bench/recorder_cpu.py [--seconds 60]

Writes --seconds of interrogator-like data (quantised wavelengths, 0.5 pm noise, a slow
drift) through the detector's recording path (compact raw + strain preview) and prints
the CPU it took as a share of one core, bytes per hour and the compression ratio against
float64 on the wire.
"""

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from schemas import frames
from schemas.layout import default_layout
from services.recorder import PassageRecorder


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--no-preview", action="store_true")
    args = ap.parse_args()
    layout = default_layout()
    rng = np.random.default_rng(1)
    groups = []
    for g in layout.groups:
        sensors = layout.sensors_in(g.name)
        lam0 = np.array([s.lambda0_nm for s in sensors])
        groups.append((g, [s.id for s in sensors], lam0))
    n_batches = int(args.seconds * 100)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        wire_bytes = 0
        cpu0 = time.process_time()
        rec = PassageRecorder(path, {})
        for b in range(n_batches):
            for g, ids, lam0 in groups:
                n = round(g.rate_hz / 100)
                first = b * n
                drift = 1e-5 * np.sin(first / g.rate_hz / 60)
                values = np.round((lam0 + drift + rng.normal(0, 5e-4, (n, lam0.size))) * 1e5) / 1e5
                batch = frames.FrameBatch(layout.site, g.name, first, first * round(1e9 / g.rate_hz),
                                          g.rate_hz, 1, values)
                wire_bytes += len(frames.encode(batch))
                rec.add_raw(g.name, batch.t0_ns, frames.encode_compact(batch))
                if not args.no_preview:
                    rec.add_strain_preview(batch, ids, lam0, np.ones(lam0.size))
        rec.finish()
        cpu = time.process_time() - cpu0
        size = path.stat().st_size
    # data generation is included in cpu: measure it alone and subtract
    cpu0 = time.process_time()
    for b in range(n_batches):
        for g, _ids, lam0 in groups:
            n = round(g.rate_hz / 100)
            np.round((lam0 + rng.normal(0, 5e-4, (n, lam0.size))) * 1e5) / 1e5
    gen = time.process_time() - cpu0
    share = (cpu - gen) / args.seconds
    print(f"recorded {args.seconds:.0f} s of live-rate data ({'raw only' if args.no_preview else 'raw + preview'})")
    print(f"recorder CPU: {100 * share:.1f} % of one core")
    print(f"file: {size / 1e6:.1f} MB -> {size * 3600 / args.seconds / 1e9:.2f} GB per hour of passages")
    print(f"compression vs float64 wire form: {wire_bytes / size:.2f}x")


if __name__ == "__main__":
    main()
