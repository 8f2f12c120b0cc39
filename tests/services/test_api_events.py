"""Server-sent events against uvicorn on loopback: live delivery, resume with Last-Event-ID,
and a client that falls behind is told and dropped without slowing ingest."""

import asyncio
import json
import time

import httpx
import pytest

from services.api.app import create_app
from services.api.events import OVERFLOW, Broker
from services.api.store import Event
from tests.services.test_api_fixtures import live_server, make_passage, publish, wheels


def _events(lines, count: int) -> list[dict]:
    """Read ``count`` events (with data) off the line iterator of an open event stream."""
    out, current = [], {}
    for line in lines:
        if line == "":
            if "data" in current:
                out.append(current)
                if len(out) == count:
                    return out
            current = {}
        elif not line.startswith(":"):
            field, _, value = line.partition(":")
            current[field] = value[1:] if value.startswith(" ") else value
    raise AssertionError(f"stream ended after {len(out)} of {count} events")


def _train(n: int, tier: str = "urgent"):
    p = make_passage(t_start_s=1_797_149_702.12 + 600 * n)
    return p, wheels(p, {(1, "left"): (tier, 0.3)})


def test_events_arrive_live_and_resume_after_the_last_event_id(tmp_path):
    app = create_app(tmp_path / "s.sqlite")
    ingestor = app.state.ingestor
    first, verdicts = _train(0)
    publish(ingestor, first, verdicts)
    with live_server(app) as base, httpx.Client(base_url=base, timeout=10) as http:
        with http.stream("GET", "/api/v1/events") as r:
            assert r.headers["content-type"].startswith("text/event-stream")
            backlog = _events(r.iter_lines(), 2)
        assert [e["event"] for e in backlog] == ["passage", "alarm"]
        assert json.loads(backlog[0]["data"])["passage_id"] == first.passage_id
        last_id = backlog[-1]["id"]

        second, verdicts = _train(1)
        publish(ingestor, second, verdicts)
        with http.stream("GET", "/api/v1/events", headers={"Last-Event-ID": last_id}) as r:
            lines = r.iter_lines()
            resumed = _events(lines, 2)
            third, verdicts = _train(2)
            publish(ingestor, third, verdicts)  # while connected: comes through the live queue
            live = _events(lines, 2)
    assert [json.loads(e["data"])["passage_id"] for e in resumed + live] == \
        [second.passage_id] * 2 + [third.passage_id] * 2
    assert [e["event"] for e in resumed + live] == ["passage", "alarm"] * 2
    assert len({e["id"] for e in backlog + resumed + live}) == 6


def test_a_client_behind_by_more_than_its_queue_is_told_and_can_resume(tmp_path):
    app = create_app(tmp_path / "s.sqlite", sse_queue_size=1)
    for n in range(3):
        publish(app.state.ingestor, *_train(n))
    store = app.state.store
    burst = store.events_after(None)
    with live_server(app) as base, httpx.Client(base_url=base, timeout=10) as http:
        with http.stream("GET", "/api/v1/events", headers={"Last-Event-ID": burst[-1].id}) as r:
            deadline = time.monotonic() + 5
            while app.state.broker.clients() == 0 and time.monotonic() < deadline:
                time.sleep(0.01)
            app.state.broker.publish(burst)  # six events at once into a queue of one
            lines = r.iter_lines()
            [told] = _events(lines, 1)
            assert told["event"] == "overflow"
            assert "reconnect with Last-Event-ID" in json.loads(told["data"])["detail"]
            assert list(lines) == []  # the server ended the stream
        deadline = time.monotonic() + 5
        while app.state.broker.clients() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert app.state.broker.dropped_clients == 1
        with http.stream("GET", "/api/v1/events", headers={"Last-Event-ID": burst[1].id}) as r:
            assert [e["id"] for e in _events(r.iter_lines(), 4)] == [e.id for e in burst[2:]]


def test_publish_never_waits_for_a_client_that_does_not_read():
    async def scenario():
        broker = Broker(queue_size=4)
        sub = broker.subscribe()
        events = [Event(f"e:{i}", "alarm", {"i": i}) for i in range(10_000)]
        t0 = time.perf_counter()
        await asyncio.to_thread(broker.publish, events)
        handed_over_s = time.perf_counter() - t0
        await asyncio.sleep(0.05)
        return sub, handed_over_s

    sub, handed_over_s = asyncio.run(scenario())
    assert sub.overflowed and sub.queue.qsize() == 1 and sub.queue.get_nowait() is OVERFLOW
    assert handed_over_s < 1.0


@pytest.mark.parametrize("bad_id", ["garbage", "other-epoch:5", ":"])
def test_an_unknown_last_event_id_gets_the_recent_backlog(tmp_path, bad_id):
    app = create_app(tmp_path / "s.sqlite")
    publish(app.state.ingestor, *_train(0))
    assert [e.kind for e in app.state.store.events_after(bad_id)] == ["passage", "alarm"]


def test_a_stream_ends_after_its_lifetime_and_the_client_resumes(tmp_path):
    app = create_app(tmp_path / "s.sqlite", sse_stream_s=0.3)
    publish(app.state.ingestor, *_train(0))
    with live_server(app) as base, httpx.Client(base_url=base, timeout=10) as http:
        with http.stream("GET", "/api/v1/events") as r:
            lines = r.iter_lines()
            first = _events(lines, 2)
            t0 = time.monotonic()
            assert list(lines) == []  # ended by the server, not by us
            assert time.monotonic() - t0 < 5
        later, verdicts = _train(1)
        publish(app.state.ingestor, later, verdicts)
        with http.stream("GET", "/api/v1/events", headers={"Last-Event-ID": first[-1]["id"]}) as r:
            assert {json.loads(e["data"])["passage_id"] for e in _events(r.iter_lines(), 2)} == {later.passage_id}
