"""A fault inside the detectors (a bug that raises) costs at most the passage it happened on:
the worker keeps running, judges the passage again from its windows at its end, and when
that fails too, keeps the passage's recording and says why."""

import time

import pytest
import zenoh
from mcap.reader import make_reader

from pipeline.detect import PassageDetector
from pipeline.segmentation import Segmenter
from schemas import keys
from schemas import recording as rec
from schemas.layout import default_layout
from schemas.messages import PassageProgress, PassageRecord, PassageStarted, WheelWindow, dumps
from services.detect import META_INCOMPLETE, DetectService
from services.transport import zenoh_config
from tests.conftest import free_port
from tests.pipeline.conftest import feed_blocks, scenario, simulate


@pytest.fixture
def worker(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    hub = zenoh.open(zenoh_config("router", listen=[endpoint]))
    service = DetectService(default_layout(), [endpoint], tmp_path, instance="w-test")
    yield service
    service.close()
    hub.close()


@pytest.fixture(scope="module")
def passage_messages():
    """Bus messages of one two-axle-bogie EMU car at 60 km/h, in the order the segmenter sent them."""
    layout = default_layout()
    blocks, _ = simulate(scenario([{"consist": "emu8", "vehicles": 1, "speed_kmh": 60, "gap_before_s": 0.5}],
                                  faults={}))
    messages = []
    for ev in feed_blocks(Segmenter(layout), blocks):
        if isinstance(ev, WheelWindow):
            h = ev.header
            messages.append((keys.wheel(layout.site, keys.passage_key(h.passage_id), h.axle_index, h.side),
                             ev.encode()))
        else:
            pkey = keys.passage_key(ev.passage_id)
            key = {PassageStarted: keys.passage_start, PassageProgress: keys.passage_progress,
                   PassageRecord: keys.passage}[type(ev)](layout.site, pkey)
            messages.append((key, dumps(ev)))
    return messages


def _run_passage(worker, messages) -> dict[str, int]:
    start, rest = messages[0], messages[1:]
    worker.handle(*start)
    now = time.monotonic()
    worker._review(now)  # the claim set is seen ...
    worker._review(now + 1.0)  # ... and settled: this worker owns the passage
    for key, payload in rest:
        worker.handle(key, payload)
    return worker.sites["demo-site"].counters.snapshot()


def _failing_add_window(fail_on_calls):
    original, calls = PassageDetector.add_window, {"n": 0}

    def add_window(self, window):
        calls["n"] += 1
        if fail_on_calls == "always" or calls["n"] in fail_on_calls:
            raise IndexError("cannot do a non-empty take from an empty axes")
        return original(self, window)
    return add_window


def test_an_early_detector_fault_costs_the_early_verdicts_not_the_passage_or_the_worker(
        worker, passage_messages, monkeypatch):
    monkeypatch.setattr(PassageDetector, "add_window", _failing_add_window({2}))
    counters = _run_passage(worker, passage_messages)
    assert counters["early_detection_failed"] == 1
    assert counters.get("detection_failed", 0) == 0
    assert counters["passages_finished"] == 1
    assert counters["verdicts"] == 8, "every wheel of the car judged at the passage end"


def test_a_detector_that_fails_at_the_end_too_leaves_a_readable_recording_that_says_why(
        worker, passage_messages, monkeypatch, tmp_path):
    monkeypatch.setattr(PassageDetector, "add_window", _failing_add_window("always"))
    counters = _run_passage(worker, passage_messages)
    assert counters["early_detection_failed"] == 1 and counters["detection_failed"] == 1
    [recording] = (tmp_path / "recordings").rglob("*.mcap")
    with recording.open("rb") as f:
        reader = make_reader(f)
        incomplete = dict(next(m for m in reader.iter_metadata() if m.name == META_INCOMPLETE).metadata)
        windows = sum(1 for _ in reader.iter_messages(topics=[rec.TOPIC_WINDOW]))
    assert "detectors failed: IndexError" in incomplete["reason"]
    assert windows == 8, "the windows are kept for a later replay"
