"""The owner's passage file: the spooled margin copied in slices, live batches after it."""

import json

import numpy as np
import pytest

from schemas import frames
from schemas import recording as rec
from schemas.frames import FrameBatch
from schemas.layout import default_layout
from services.passage_file import PassageFile
from services.recorder import read_messages
from services.workers import RawSpool

LAYOUT = default_layout()


def _batch(i: int) -> bytes:
    """Batch i of the foot group: 50 frames (10 ms), strain rising by 1 ue per batch."""
    sensors = LAYOUT.sensors_in("foot")
    lam0 = np.array([s.lambda0_nm for s in sensors])
    k_nm_per_ue = np.array([s.k_pm_per_ue for s in sensors]) / 1000.0
    values = np.round((lam0 + i * k_nm_per_ue) * 1e5)[None, :].repeat(50, axis=0) / 1e5
    return frames.encode_compact(FrameBatch(LAYOUT.site, "foot", 50 * i, 1_765_000_000_000_000_000 + 10_000_000 * i,
                                            5000.0, LAYOUT.layout_id(), values))


def _spool(tmp_path, n: int) -> RawSpool:
    spool = RawSpool(tmp_path / "p.raw")
    for i in range(n):
        spool.append(_batch(i))
    return spool


def test_margin_and_live_batches_are_all_recorded_in_order_with_their_preview(tmp_path):
    spool = _spool(tmp_path, 300)  # 3 s spooled before ownership
    f = PassageFile(tmp_path / "p.mcap", {}, LAYOUT, spool)
    f.copy_raw(16)  # one slice between two messages
    assert f.raw_pending == 284
    with pytest.raises(ValueError, match="pending"):  # a live batch never jumps the margin
        f.add_latest(frames.decode(_batch(0)), _batch(0))
    for i in range(300, 320):  # live batches keep arriving while the margin is copied
        spool.append(_batch(i))
    f.copy_raw(16)
    assert f.raw_pending == 288
    f.copy_raw()
    for i in range(320, 330):  # caught up: each live batch recorded from the worker's copy
        stored = _batch(i)
        spool.append(stored)
        f.add_latest(frames.decode(stored), stored)
        assert f.raw_pending == 0
    path = f.finish()
    raw = [b for m in read_messages(path, topics=[rec.raw_topic("foot")]) for b in frames.decode_all(m.data)]
    first = [b.first_sample_index for b in raw]
    assert first[0] == 0 and sum(b.frame_count for b in raw) == 330 * 50
    assert first == sorted(first), "raw in spool order"
    preview = [json.loads(m.data) for m in read_messages(path, topics=[rec.preview_topic("foot")])]
    assert len(preview) == 330 * (50 // round(5000 / rec.PREVIEW_MAX_RATE_HZ))  # every batch, margin included
    # Zero: the median over the file's first second (batches 0-99, 0-99 ue): 49.5 ue.
    assert preview[0]["SF01"] == -49.5 and preview[-1]["SF01"] == 329 - 49.5
    assert not f.part_path.exists()


def test_an_abandoned_file_leaves_nothing_behind(tmp_path):
    f = PassageFile(tmp_path / "p.mcap", {}, LAYOUT, _spool(tmp_path, 50))
    f.copy_raw(16)
    f.abandon()
    assert not (tmp_path / "p.mcap").exists() and not f.part_path.exists()
