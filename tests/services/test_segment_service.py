"""The segmentation service publishes what the segmenter finds, each on its own key."""

import threading

import pytest
import zenoh

from schemas import frames, keys
from schemas.layout import default_layout
from schemas.messages import PassageProgress, PassageRecord, PassageStarted, WheelWindow
from services.segment import SegmentService
from services.transport import zenoh_config
from tests.conftest import free_port, wait_until
from tests.pipeline.conftest import scenario, simulate


@pytest.fixture
def hub():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(zenoh_config("router", listen=[endpoint]))
    yield endpoint
    session.close()


def test_progress_comes_on_its_own_key_between_start_and_record(hub):
    layout = default_layout()
    site = layout.site
    blocks, _ = simulate(scenario([{"consist": "metro6", "vehicles": 1, "speed_kmh": 100,
                                    "direction": "+x", "gap_before_s": 1.0}]))
    service = SegmentService(layout, [hub])
    stop = threading.Event()
    thread = threading.Thread(target=service.run, args=(stop,), daemon=True)
    thread.start()
    session = zenoh.open(zenoh_config("client", connect=[hub]))
    received: list[tuple[str, bytes]] = []
    sub = session.declare_subscriber(keys.stage(site, "passage"),
                                     lambda s: received.append((str(s.key_expr), s.payload.to_bytes())))
    wheels = session.declare_subscriber(keys.stage(site, "wheel"), lambda s: received.append(
        (str(s.key_expr), s.payload.to_bytes())))
    pubs = {g.name: session.declare_publisher(keys.raw(site, g.name)) for g in layout.groups}
    assert wait_until(lambda: all(p.matching_status.matching for p in pubs.values()))
    for b in blocks:
        rate = layout.group(b.group).rate_hz
        pubs[b.group].put(frames.encode(frames.FrameBatch(site, b.group, b.first_sample_index,
                                                          round(b.t0_s * 1e9), rate, layout.layout_id(),
                                                          b.wavelengths_nm)))
    assert wait_until(lambda: any(k.count("/") == 3 and "/passage/" in k for k, _ in received))
    stop.set()
    thread.join(10)
    sub.undeclare()
    wheels.undeclare()
    session.close()

    kinds = []
    for key, payload in received:
        if "/wheel/" in key:
            kinds.append(("window", WheelWindow.decode(payload).header.passage_id))
            continue
        pkey = key.split("/")[3]
        if key.endswith("/start"):
            event = PassageStarted.model_validate_json(payload)
            assert key == keys.passage_start(site, pkey)
        elif key.endswith("/progress"):
            event = PassageProgress.model_validate_json(payload)
            assert key == keys.passage_progress(site, pkey)
        else:
            event = PassageRecord.model_validate_json(payload)
            assert key == keys.passage(site, pkey)
        assert keys.passage_key(event.passage_id) == pkey
        kinds.append((type(event).__name__, event.passage_id))
    names = [k for k, _ in kinds]
    assert names[0] == "PassageStarted" and names[-1] == "PassageRecord"
    assert names.count("window") == 8 and names.count("PassageProgress") > 10
    assert len({pid for _, pid in kinds}) == 1
