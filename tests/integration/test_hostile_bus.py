"""10^4 malformed or hostile messages on the raw and window keys: segmentation and detector
keep running, and every message is counted, in the services' counters and in the counter
snapshots they publish for /metrics."""

import json
import struct
import threading

import numpy as np
import pytest
import zenoh

from schemas import frames, keys
from schemas.layout import default_layout
from schemas.messages import GroupWindowHeader, WheelWindow, WindowHeader
from services.detect import DetectService
from services.segment import SegmentService
from services.transport import zenoh_config
from tests.conftest import free_port
from tests.conftest import wait_until

pytestmark = pytest.mark.slow

MESSAGES_PER_KEY = 5_000
PKEY = "20260101T000000000Z"
DETECT_COUNTERS = ("malformed_raw", "refused_raw", "malformed_wheel", "refused_foreign", "refused_window",
                   "windows_without_passage")
SEGMENT_COUNTERS = ("malformed_batches", "refused_batches")


def _hostile_batches(rng, layout, n):
    lid = layout.layout_id()
    good = frames.encode(frames.FrameBatch(layout.site, "foot", 0, 0, 5000.0, lid, np.zeros((50, 42))))
    bad_version = good[:4] + struct.pack("<H", 7) + good[6:]
    huge_frames, huge_sensors = bytearray(good), bytearray(good)
    struct.pack_into("<I", huge_frames, 32, 2**31)  # n_frames of the fixed header "<4sHHQqdIHIBB"
    struct.pack_into("<H", huge_sensors, 36, 65535)  # n_sensors
    variants = [
        bad_version, bytes(huge_frames), bytes(huge_sensors), good[:-3], good + b"\0" * 8, b"", b"TSFB" + bytes(100),
        b"TSFI" + good[4:],  # compact magic on a float64 body: wrong size
        frames.encode(frames.FrameBatch(layout.site, "foot", 0, 0, 5000.0, lid, np.zeros((50, 7)))),
        frames.encode(frames.FrameBatch("other-site", "foot", 0, 0, 5000.0, lid, np.zeros((50, 42)))),
        frames.encode(frames.FrameBatch(layout.site, "foot", 0, 0, 5000.0, 12345, np.zeros((50, 42)))),
        frames.encode(frames.FrameBatch(layout.site, "rail", 0, 0, 5000.0, lid, np.zeros((50, 42)))),
        frames.encode(frames.FrameBatch(layout.site, "foot", 0, 0, 4999.0, lid, np.zeros((50, 42)))),
    ]
    out = []
    for i in range(n):
        if i % 3 == 0:
            out.append(variants[i // 3 % len(variants)])
        else:
            out.append(bytes(rng.integers(0, 256, int(rng.integers(0, 3000)), dtype=np.uint8)))
    return out


def _window(layout, **changes):
    sensors = [s.id for s in layout.sensors_in("foot")][:21]
    group = GroupWindowHeader(group="foot", rate_hz=5000.0, first_sample_index=0, t0_s=0.0,
                              sensor_ids=sensors, frame_count=10)
    fields = dict(passage_id=f"{layout.site}/2026-01-01T00:00:00.000Z", site=layout.site,
                  layout_id=layout.layout_id(), axle_index=1, side="left", rail="north", direction="+x",
                  t_center_s=0.0, speed_kmh=40.0, groups=[group])
    fields.update(changes)
    header = WindowHeader(**fields)
    return WheelWindow(header, {g.group: np.zeros((g.frame_count, len(g.sensor_ids))) for g in header.groups})


def _hostile_windows(rng, layout, n):
    good = _window(layout).encode()
    head_len = struct.unpack_from("<I", good, 4)[0]
    stranger = GroupWindowHeader(group="foot", rate_hz=5000.0, first_sample_index=0, t0_s=0.0,
                                 sensor_ids=["NOPE-1"], frame_count=10)
    variants = [
        good,  # well formed, but no such passage is open
        good[:-8], good + b"\0" * 8, b"TSWW" + struct.pack("<I", 2**31), b"TSWW\0\0\0\0",
        good[:8] + b"{" * head_len + good[8 + head_len:],
        good.replace(b'"frame_count":10', b'"frame_count":99999999'),
        good.replace(b"trackside.window/1", b"trackside.window/9"),
        _window(layout, site="other-site").encode(), _window(layout, layout_id=12345).encode(),
        _window(layout, groups=[stranger]).encode(),
        _window(layout, groups=[stranger.model_copy(update={"group": "rail"})]).encode(),
    ]
    out = []
    for i in range(n):
        if i % 3 == 0:
            out.append(variants[i // 3 % len(variants)])
        else:
            out.append(bytes(rng.integers(0, 256, int(rng.integers(0, 3000)), dtype=np.uint8)))
    return out


def _total(snapshot: dict, names) -> int:
    return sum(snapshot.get(k, 0) for k in names)


def test_ten_thousand_hostile_messages_are_counted_and_nothing_crashes(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    hub = zenoh.open(zenoh_config("router", listen=[endpoint]))
    layout = default_layout()
    published: dict[str, dict] = {}
    metrics_sub = hub.declare_subscriber(f"trackside/{layout.site}/metrics/**", lambda s: published.__setitem__(
        str(s.key_expr).split("/")[3], json.loads(s.payload.to_bytes())["counters"]))
    detect = DetectService(layout, [endpoint], tmp_path, instance="hostile-test")
    segment = SegmentService(layout, [endpoint])
    stop = threading.Event()
    threads = [threading.Thread(target=s.run, args=(stop,), daemon=True) for s in (detect, segment)]
    for t in threads:
        t.start()
    sender = zenoh.open(zenoh_config("client", connect=[endpoint]))
    try:
        rng = np.random.default_rng(9)
        raw_key = keys.raw(layout.site, "foot")
        wheel_key = keys.wheel(layout.site, PKEY, 1, "left")
        pubs = {k: sender.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
                for k in (raw_key, wheel_key)}
        assert wait_until(lambda: all(p.matching_status.matching for p in pubs.values()), 20)
        payloads = [(raw_key, p) for p in _hostile_batches(rng, layout, MESSAGES_PER_KEY)]
        payloads += [(wheel_key, p) for p in _hostile_windows(rng, layout, MESSAGES_PER_KEY)]
        for i, (key, payload) in enumerate(payloads):
            if i % 500 == 0:  # stay within the services' bounded queues: every message must be handled
                assert wait_until(lambda: max(detect.queue.qsize(), segment.queue.qsize()) < 1000, 60, 0.02)
            pubs[key].put(payload)

        sent = len(payloads)
        assert sent == 10_000
        assert wait_until(lambda: _total(detect.counters.snapshot(), DETECT_COUNTERS) == sent
                          and _total(segment.counters.snapshot(), SEGMENT_COUNTERS) == MESSAGES_PER_KEY, 120), \
            (detect.snapshot(), segment.snapshot())
        assert detect.queue.dropped == 0 and segment.queue.dropped == 0
        d = detect.counters.snapshot()
        assert d["refused_foreign"] >= 2 * MESSAGES_PER_KEY // 3 // 12 and d["refused_window"] > 0
        assert d["windows_without_passage"] > 0 and d["refused_raw"] > 0
        assert all(t.is_alive() for t in threads)
        # What /metrics aggregates: the snapshots each service publishes every 5 s.
        assert wait_until(lambda: _total(published.get("detect", {}), DETECT_COUNTERS) == sent
                          and _total(published.get("segment", {}), SEGMENT_COUNTERS) == MESSAGES_PER_KEY, 15), \
            published
        assert not list(tmp_path.rglob("*.mcap*")), "garbage must not open recordings"
    finally:
        stop.set()
        for t in threads:
            t.join(10)
        sender.close()
        metrics_sub.undeclare()
        hub.close()
    assert not any(t.is_alive() for t in threads)
