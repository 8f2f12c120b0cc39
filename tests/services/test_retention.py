"""Retention deletes old recordings and keeps within budget, never one with an open alarm."""

from pathlib import Path

from fastapi.testclient import TestClient

from schemas.messages import Alarm
from services.api.app import create_app
from services.api.models import RecordingIndex
from services.api.store import Store
from services.retention import RetentionPolicy, StoredRecording, plan_deletions

DAY = 86400.0


def _rec(i, age_days, size_gb, open_alarms=0):
    return StoredRecording(f"s/p{i}", Path(f"/x/p{i}.mcap"), 1000 * DAY - age_days * DAY, int(size_gb * 1e9),
                           open_alarms)


def test_age_limit_deletes_only_old_files_without_open_alarms():
    recs = [_rec(0, 400, 1), _rec(1, 380, 1, open_alarms=2), _rec(2, 10, 1)]
    doomed = plan_deletions(recs, RetentionPolicy(max_age_days=365, max_total_gb=None), 1000 * DAY)
    assert [r.passage_id for r in doomed] == ["s/p0"]


def test_budget_deletes_oldest_first_and_skips_open_alarms():
    recs = [_rec(0, 30, 4, open_alarms=1), _rec(1, 20, 4), _rec(2, 10, 4), _rec(3, 1, 4)]
    doomed = plan_deletions(recs, RetentionPolicy(max_age_days=None, max_total_gb=9), 1000 * DAY)
    assert [r.passage_id for r in doomed] == ["s/p1", "s/p2"]


def test_budget_that_only_open_alarms_exceed_deletes_nothing():
    recs = [_rec(0, 30, 4, open_alarms=1), _rec(1, 20, 4, open_alarms=1)]
    assert plan_deletions(recs, RetentionPolicy(max_age_days=None, max_total_gb=1), 1000 * DAY) == []


def test_the_api_deletes_old_recordings_but_keeps_one_with_an_open_alarm(tmp_path):
    recordings = tmp_path / "recordings"
    recordings.mkdir()
    store = Store(tmp_path / "s.sqlite")
    for name, alarm in (("old-quiet", False), ("old-alarmed", True), ("new", False)):
        f = recordings / f"{name}.mcap"
        f.write_bytes(b"\0" * 1000)
        t = 1000.0 if name.startswith("old") else 2e9
        store.add_recording(RecordingIndex(passage_id=f"demo-site/{name}", site="demo-site", path=str(f),
                                           t_start_s=t - 10, t_end_s=t, axle_count=4, alarms=int(alarm)))
        if alarm:
            store.add_alarm(Alarm(alarm_id=f"demo-site/{name}/1/left", passage_id=f"demo-site/{name}",
                                  site="demo-site", axle_index=1, side="left", tier="urgent", t_s=t,
                                  reason="flat"))
    app = create_app(tmp_path / "s.sqlite", data_dir=tmp_path, retention=RetentionPolicy(max_age_days=30))
    with TestClient(app):
        deleted = app.state.retention_pass()
    assert deleted == ["demo-site/old-quiet"]
    assert sorted(p.name for p in recordings.iterdir()) == ["new.mcap", "old-alarmed.mcap"]
