"""Replay refuses what it cannot replay, naming the file and the problem."""

import subprocess
import sys

import numpy as np
from mcap.writer import Writer

from schemas import frames
from schemas.frames import FrameBatch
from schemas.layout import default_layout
from services.recorder import PassageRecorder


def _replay(path):
    return subprocess.run([sys.executable, "-m", "services.cli", "replay", str(path)],
                          capture_output=True, text=True, timeout=120)


def test_not_mcap(tmp_path):
    bad = tmp_path / "a.mcap"
    bad.write_text("not mcap at all")
    r = _replay(bad)
    assert r.returncode == 2 and "a.mcap" in r.stderr and "not a readable MCAP file" in r.stderr


def test_newer_recording_format_is_refused(tmp_path):
    path = tmp_path / "future.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="trackside.recording/2", library="future")
        w.finish()
    r = _replay(path)
    assert r.returncode == 2 and "trackside.recording/2 is newer" in r.stderr


def test_missing_layout_is_named(tmp_path):
    path = tmp_path / "nolayout.mcap"
    PassageRecorder(path, {"trackside.software": {"version": "0.1.0"}}).finish()
    r = _replay(path)
    assert r.returncode == 2 and "no recorded layout" in r.stderr


def test_replay_never_writes_over_the_recording(tmp_path):
    layout = default_layout()
    path = tmp_path / "quiet.mcap"
    rec = PassageRecorder(path, {"trackside.layout": {"layout": layout.model_dump(by_alias=True, mode="json")}})
    lam0 = np.array([s.lambda0_nm for s in layout.sensors_in("foot")])
    for i in range(20):
        batch = FrameBatch(layout.site, "foot", 50 * i, 10_000_000 * i, 5000.0, layout.layout_id(),
                           np.tile(lam0, (50, 1)))
        rec.add_raw("foot", batch.t0_ns, frames.encode_compact(batch))
    rec.finish()
    before = path.read_bytes()
    r = _replay(path)
    assert r.returncode == 0, r.stderr
    assert "replayed under the current defaults" in r.stdout
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["quiet.mcap"]
