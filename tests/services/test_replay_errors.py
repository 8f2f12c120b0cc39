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


def _quiet_recording(path, groups):
    """Two tenths of a second of unloaded track for the layout's ``groups``."""
    layout = default_layout()
    rec = PassageRecorder(path, {"trackside.layout": {"layout": layout.model_dump(by_alias=True, mode="json")}})
    for g in layout.groups:
        if g.name not in groups:
            continue
        lam0 = np.array([s.lambda0_nm for s in layout.sensors_in(g.name)])
        n = round(g.rate_hz / 100)
        for i in range(20):
            batch = FrameBatch(layout.site, g.name, n * i, 10_000_000 * i, g.rate_hz, layout.layout_id(),
                               np.tile(lam0, (n, 1)))
            rec.add_raw(g.name, batch.t0_ns, frames.encode_compact(batch))
    rec.finish()


def test_missing_raw_channel_is_named(tmp_path):
    path = tmp_path / "footonly.mcap"
    _quiet_recording(path, {"foot"})
    r = _replay(path)
    assert r.returncode == 2 and "footonly.mcap" in r.stderr and "no channel /raw/web" in r.stderr


def test_replay_never_writes_over_the_recording(tmp_path):
    path = tmp_path / "quiet.mcap"
    _quiet_recording(path, {"foot", "web"})
    before = path.read_bytes()
    r = _replay(path)
    assert r.returncode == 0, r.stderr
    assert "replayed under the current defaults" in r.stdout
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["quiet.mcap"]
