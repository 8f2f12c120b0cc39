"""Early verdicts and alarms: detectors publish each wheel's flat verdict while the train is
still on the array (polygon pending) and the final one at passage end, on the same keys.
The store keeps the final verdict, the highest alarm tier and the acknowledgement, and the
event stream tells a control room of a new alarm and of an escalation, not of a repeat."""

from fastapi.testclient import TestClient

from schemas import keys
from schemas.messages import PassageProgress, PolygonResult, dumps
from services.api.app import create_app
from tests.services.test_api_fixtures import make_alarm, make_passage, make_verdict, publish, recording_index, wheels

KEY = "correct-horse-battery-staple"


def _early(v):
    return v.model_copy(update={"polygon": PolygonResult(status="pending", detected=False)})


def _send_verdict(ingestor, v):
    ingestor.handle(keys.verdict(v.site, keys.passage_key(v.passage_id), v.axle_index, v.side), dumps(v))


def _send_alarm(ingestor, a):
    ingestor.handle(keys.alarm(a.site, keys.passage_key(a.passage_id), a.axle_index, a.side), dumps(a))


def _event_kinds(store):
    return [e.kind for e in store.events_after(None, backlog=1000)]


def test_the_report_shows_polygon_pending_until_the_final_verdict_replaces_the_early_one(tmp_path):
    app = create_app(tmp_path / "s.sqlite")
    ingestor = app.state.ingestor
    p = make_passage()
    finals = wheels(p, {(2, "left"): ("maintenance", 0.15)})
    for v in finals:
        _send_verdict(ingestor, _early(v))
    ingestor.handle(keys.passage(p.site, keys.passage_key(p.passage_id)), dumps(p))
    with TestClient(app) as c:
        report = c.get(f"/api/v1/trains/{p.passage_id}/report").json()
        assert {w["polygon_status"] for w in report["wheels"]} == {"pending"}
        assert not report["complete"] and len(report["pending_wheels"]) == 4
        waiting = c.get(f"/api/v1/trains/{p.passage_id}")
        assert waiting.status_code == 409 and "polygon pending" in waiting.json()["detail"]

        for v in finals:
            _send_verdict(ingestor, v)
        _send_verdict(ingestor, _early(finals[0]))  # a late repeat of an early verdict
        report = c.get(f"/api/v1/trains/{p.passage_id}/report").json()
        assert {w["polygon_status"] for w in report["wheels"]} == {"judged"}
        assert report["complete"] and report["pending_wheels"] == []
        assert c.get(f"/api/v1/trains/{p.passage_id}").status_code == 200
        history = c.get("/api/v1/wheels/EMU-0420-1/2/left/history").json()
        assert [pt["flat_depth_mm"] for pt in history["points"]] == [0.15]


def test_an_alarm_repeated_at_passage_end_keeps_its_ack_and_is_raised_not_lowered(tmp_path):
    app = create_app(tmp_path / "s.sqlite", api_key=KEY)
    ingestor, store = app.state.ingestor, app.state.store
    p = make_passage()
    early = make_alarm(make_verdict(p, 1, "right", "maintenance", 0.2), reason="flat 0.2 mm")
    _send_alarm(ingestor, early)
    _send_alarm(ingestor, early)  # identical repeat: no second event
    assert _event_kinds(store) == ["alarm"]
    with TestClient(app) as c:
        acked = c.post(f"/api/v1/alarms/{early.alarm_id}/ack", headers={"X-API-Key": KEY},
                       json={"operator": "J. Doe", "comment": "watching it"})
        assert acked.status_code == 200
        final = early.model_copy(update={"tier": "urgent", "reason": "flat 0.2 mm; polygon order 20"})
        _send_alarm(ingestor, final)
        _send_alarm(ingestor, early)  # an out-of-order early copy does not lower it
        alarm = c.get(f"/api/v1/alarms/{early.alarm_id}").json()
    assert (alarm["tier"], alarm["detector_tier"], alarm["reason"]) == ("urgent", "urgent", final.reason)
    assert (alarm["state"], alarm["acked_by"], alarm["ack_comment"]) == ("acknowledged", "J. Doe", "watching it")
    assert _event_kinds(store) == ["alarm", "ack", "escalation"]
    [escalation] = [e for e in store.events_after(None) if e.kind == "escalation"]
    assert escalation.data["tier"] == "urgent" and escalation.data["alarm_id"] == early.alarm_id


def test_an_early_alarm_is_escalated_once_its_passage_names_a_repeat_offender(tmp_path):
    app = create_app(tmp_path / "s.sqlite")
    ingestor, store = app.state.ingestor, app.state.store
    for n in range(2):  # two earlier passages on which the wheel alarmed
        p = make_passage(t_start_s=1_797_149_702.12 + 86_400 * n)
        publish(ingestor, p, wheels(p, {(1, "left"): ("maintenance", 0.12)}))
    p = make_passage(t_start_s=1_797_149_702.12 + 2 * 86_400)
    v = make_verdict(p, 1, "left", "maintenance", 0.14)
    _send_verdict(ingestor, _early(v))
    _send_alarm(ingestor, make_alarm(v))
    early = store.alarm(make_alarm(v).alarm_id)
    assert (early["tier"], early["vehicle"]) == ("maintenance", None)  # whose wheel is not known yet
    ingestor.handle(keys.passage(p.site, keys.passage_key(p.passage_id)), dumps(p))
    raised = store.alarm(make_alarm(v).alarm_id)
    assert (raised["tier"], raised["detector_tier"], raised["vehicle"]) == ("urgent", "maintenance", "EMU-0420-1")
    assert "repeat offender" in raised["escalation"]
    assert _event_kinds(store)[-3:] == ["alarm", "passage", "escalation"]
    _send_alarm(ingestor, make_alarm(v))  # the final alarm, same tier: nothing new
    assert _event_kinds(store)[-1] == "escalation" and store.alarm(raised["alarm_id"])["tier"] == "urgent"


def test_progress_and_start_notices_are_neither_stored_nor_counted_malformed(tmp_path):
    app = create_app(tmp_path / "s.sqlite")
    ingestor, store = app.state.ingestor, app.state.store
    p = make_passage()
    pkey = keys.passage_key(p.passage_id)
    progress = PassageProgress(passage_id=p.passage_id, site=p.site, layout_id=1, t_known_s=p.t_start_s + 2,
                               axles_published=1, direction="+x")
    ingestor.handle(keys.passage_progress(p.site, pkey), dumps(progress))
    ingestor.handle(keys.passage_start(p.site, pkey), b"{}")
    assert store.totals()["passages"] == 0
    assert ingestor.counters.snapshot().get("malformed_passage", 0) == 0
    ingestor.handle(keys.passage(p.site, pkey) + "/other", b"{}")
    assert ingestor.counters.snapshot()["malformed_passage"] == 1


def test_a_passage_record_without_train_id_does_not_erase_the_described_identity(tmp_path):
    app = create_app(tmp_path / "s.sqlite")
    ingestor, store = app.state.ingestor, app.state.store
    described = make_passage(train_id="EMU-0420")  # the worker's record, matched to the describer
    publish(ingestor, described, wheels(described, {(1, "left"): ("watch", 0.06)}))
    ingestor.handle(keys.passage(described.site, keys.passage_key(described.passage_id)),
                    dumps(described.model_copy(update={"train_id": None})))  # the segmenter's, late
    assert store.passage(described.passage_id).train_id == "EMU-0420"
    assert store.alarm(make_alarm(make_verdict(described, 1, "left", "watch")).alarm_id)["vehicle"] == "EMU-0420-1"


def test_the_recording_index_names_the_wheels_of_a_passage_recorded_without_train_id(tmp_path):
    app = create_app(tmp_path / "s.sqlite")
    ingestor, store = app.state.ingestor, app.state.store
    for n in range(2):  # two earlier passages of the same train on which the wheel alarmed
        p = make_passage(t_start_s=1_797_149_702.12 + 86_400 * n)
        publish(ingestor, p, wheels(p, {(1, "left"): ("maintenance", 0.12)}))
    p = make_passage(t_start_s=1_797_149_702.12 + 2 * 86_400)
    anonymous = p.model_copy(update={"train_id": None})  # the segmenter's record, as published live
    publish(ingestor, anonymous, wheels(p, {(1, "left"): ("maintenance", 0.14)}),
            recording=recording_index(p, tmp_path / "x.mcap", alarms=1))  # the worker's index has the id
    assert store.passage(p.passage_id).train_id == "EMU-0420"
    alarm = store.alarm(f"{p.passage_id}/1/left")
    assert (alarm["vehicle"], alarm["tier"]) == ("EMU-0420-1", "urgent")  # repeat offender, third time
    assert _event_kinds(store)[-1] == "escalation"
