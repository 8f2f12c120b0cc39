"""Audit replay speed: an 8-car EMU passage at 50 km/h, replayed from MCAP.

    .venv/bin/python bench/replay_speed.py [--speed 50]

Simulates the passage, imports it into an MCAP file (as a recording would hold it), then
times `replay_file` (decode raw, segmentation, both detectors) in CPU seconds and prints
the ratio to the data's real duration.
"""

import argparse
import tempfile
import time
from pathlib import Path

from interrogator_sim import load_scenario, write_recording
from schemas.layout import default_layout
from services.convert import import_dir
from services.replay import replay_file


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--speed", type=float, default=50.0)
    args = ap.parse_args()
    scenario = load_scenario({"schema": "trackside.scenario/1", "seed": 11, "quiet_before_s": 12,
                              "quiet_after_s": 4,
                              "trains": [{"consist": "emu8", "speed_kmh": args.speed, "direction": "+x"}]})
    with tempfile.TemporaryDirectory() as tmp:
        folder = write_recording(scenario, default_layout(), Path(tmp) / "rec")
        path = import_dir(folder, Path(tmp) / "rec.mcap")
        duration_s = sum(1 for _ in open(folder / "web.csv")) / 1000.0
        cpu0 = time.process_time()
        diff = replay_file(path)
        cpu = time.process_time() - cpu0
    print(f"8-car EMU at {args.speed:.0f} km/h: {duration_s:.1f} s of data, {len(diff.replayed)} wheels replayed")
    print(f"replay CPU {cpu:.2f} s -> {duration_s / cpu:.1f}x real time")


if __name__ == "__main__":
    main()
