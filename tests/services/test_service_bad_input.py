"""Hostile input on the bus is counted and logged, and never stops a service."""

import threading

import numpy as np
import pytest
import zenoh

from schemas import frames, keys
from schemas.layout import default_layout
from services.detect import DetectService
from services.segment import SegmentService
from services.transport import zenoh_config
from tests.conftest import free_port, wait_until


@pytest.fixture
def hub():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(zenoh_config("router", listen=[endpoint]))
    yield endpoint
    session.close()


def _garbage(rng, layout):
    good = frames.FrameBatch(layout.site, "foot", 0, 0, 5000.0, layout.layout_id(), np.zeros((50, 42)))
    wrong_count = frames.FrameBatch(layout.site, "foot", 0, 0, 5000.0, layout.layout_id(), np.zeros((50, 7)))
    foreign = frames.FrameBatch("other-site", "foot", 0, 0, 5000.0, layout.layout_id(), np.zeros((50, 42)))
    old_layout = frames.FrameBatch(layout.site, "foot", 0, 0, 5000.0, 12345, np.zeros((50, 42)))
    payloads = [frames.encode(wrong_count), frames.encode(foreign), frames.encode(old_layout),
                frames.encode(good)[:-3], b"", b"TSFB" + bytes(100)]
    while len(payloads) < 300:
        payloads.append(bytes(rng.integers(0, 256, int(rng.integers(0, 400)), dtype=np.uint8)))
    return payloads


def _publishers(hub, keys_):
    """A client session with one publisher per key, returned once every key has a subscriber."""
    session = zenoh.open(zenoh_config("client", connect=[hub]))
    pubs = {k: session.declare_publisher(k) for k in keys_}
    assert wait_until(lambda: all(p.matching_status.matching for p in pubs.values()))
    return session, pubs


def _run(service):
    stop = threading.Event()
    thread = threading.Thread(target=service.run, args=(stop,), daemon=True)
    thread.start()
    return stop, thread


def test_segmentation_counts_hostile_frames_and_keeps_running(hub):
    layout = default_layout()
    service = SegmentService(layout, [hub])
    stop, thread = _run(service)
    raw_key = keys.raw(layout.site, "foot")
    pub, pubs = _publishers(hub, [raw_key])
    payloads = _garbage(np.random.default_rng(3), layout)
    for p in payloads:
        pubs[raw_key].put(p)
    ok = wait_until(lambda: sum(service.counters.snapshot().get(k, 0) for k in
                           ("malformed_batches", "refused_batches")) == len(payloads))
    c = service.counters.snapshot()
    assert ok, (c, len(payloads), service.queue.dropped)
    assert c["refused_batches"] >= 3 and c["malformed_batches"] >= 290
    assert thread.is_alive()
    stop.set()
    thread.join(10)
    pub.close()
    assert not thread.is_alive()


def test_a_segmenter_fault_restarts_segmentation_instead_of_stopping_it(hub, monkeypatch):
    layout = default_layout()
    service = SegmentService(layout, [hub])
    faulty = service.segmenter
    batch = frames.encode(frames.FrameBatch(layout.site, "foot", 0, 0, 5000.0, layout.layout_id(),
                                            np.full((50, 42), 1550.0)))

    def bug(*args):
        raise IndexError("index 3 is out of bounds for axis 0 with size 3")
    monkeypatch.setattr(faulty, "feed", bug)
    service.handle(batch)
    assert service.counters.snapshot()["segmenter_faults"] == 1
    assert service.segmenter is not faulty
    service.handle(batch)  # the next batch goes to the new segmenter
    assert service.counters.snapshot()["segmenter_faults"] == 1
    assert service.counters.snapshot()["frames_foot"] == 100
    service.close()


def test_detector_counts_hostile_windows_and_passages_and_keeps_running(hub, tmp_path):
    layout = default_layout()
    service = DetectService(layout, [hub], tmp_path)
    stop, thread = _run(service)
    targets = [keys.raw(layout.site, "foot"), keys.wheel(layout.site, "20260101T000000000Z", 1, "left"),
               keys.passage(layout.site, "20260101T000000000Z"),
               keys.passage_start(layout.site, "20260101T000000000Z")]
    pub, pubs = _publishers(hub, targets)
    rng = np.random.default_rng(4)
    n = 0
    for p in _garbage(rng, layout)[:100]:
        for key in targets:
            pubs[key].put(p)
            n += 1
    pubs[targets[2]].put(b'{"schema": "trackside.passage/9"}')
    n += 1
    counted = ("malformed_raw", "malformed_wheel", "malformed_passage", "refused_raw", "refused_foreign")
    ok = wait_until(lambda: sum(service.counters.snapshot().get(k, 0) for k in counted) == n)
    assert ok, (service.counters.snapshot(), n)
    assert thread.is_alive()
    stop.set()
    thread.join(10)
    pub.close()
    assert not list(tmp_path.rglob("*.mcap*")), "garbage must not open recordings"
