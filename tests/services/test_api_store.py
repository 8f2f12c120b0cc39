"""The API store: migrations keep old databases readable, a lost or corrupt store is rebuilt
from the recordings and the journal of acknowledgements and configuration changes, and
nothing committed is lost when the API is killed."""

import signal
import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

from fastapi.testclient import TestClient

from services.api.app import create_app
from services.api.journal import Journal
from services.api.rebuild import open_store, rebuild_from_recordings
from services.api.store import _MIGRATIONS, SCHEMA_VERSION, Store
from tests.services.test_api_fixtures import make_passage, wheels, write_recording


def test_a_version_1_database_is_migrated_and_keeps_its_rows(tmp_path):
    path = tmp_path / "old.sqlite"
    with sqlite3.connect(path) as c:
        c.executescript(_MIGRATIONS[1] + "PRAGMA user_version = 1;")
        c.execute("INSERT INTO alarms (alarm_id, passage_id, site, axle_index, side, tier, tier_rank, t_s, reason) "
                  "VALUES ('s/t/1/left', 's/t', 's', 1, 'left', 'urgent', 3, 5.0, 'flat')")
    store = Store(path)
    rows, total = store.alarms()
    assert total == 1
    assert (rows[0]["tier"], rows[0]["detector_tier"], rows[0]["state"]) == ("urgent", "urgent", "open")
    assert sqlite3.connect(path).execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION


def _two_recorded_passages(data_dir):
    out = []
    for n in range(2):
        p = make_passage(t_start_s=1_797_149_702.12 + 3600 * n)
        verdicts = wheels(p, {(2, "right"): ("watch", 0.05)})
        write_recording(data_dir, p, verdicts)
        out.append((p, verdicts))
    return out


def test_rebuild_from_recordings_restores_passages_verdicts_alarms_and_histories(tmp_path):
    recorded = _two_recorded_passages(tmp_path)
    (tmp_path / "recordings" / "demo-site" / "broken.mcap").write_bytes(b"not an mcap file")
    summary = rebuild_from_recordings(tmp_path)
    assert (summary.files, summary.passages, summary.verdicts, summary.alarms) == (2, 2, 8, 2)
    assert len(summary.skipped) == 1 and "broken.mcap" in summary.skipped[0]
    store = Store(tmp_path / "trackside.sqlite")
    assert store.totals() == {"passages": 2, "verdicts": 8, "alarms": 2, "recordings": 2}
    history = store.wheel_history("EMU-0420-1", 2, "right")
    assert [h["passage_id"] for h in history] == [p.passage_id for p, _ in recorded]
    assert [h["damage_score"] for h in history] == [1.0, 1.8]


def test_a_missing_store_is_rebuilt_on_open(tmp_path):
    _two_recorded_passages(tmp_path)
    store = open_store(tmp_path / "trackside.sqlite", tmp_path)
    assert store.totals()["alarms"] == 2


def test_a_corrupt_store_is_moved_aside_and_rebuilt(tmp_path):
    _two_recorded_passages(tmp_path)
    path = tmp_path / "trackside.sqlite"
    path.write_bytes(b"SQLite format 3\x00" + b"\xff" * 4096)
    store = open_store(path, tmp_path)
    assert store.totals()["passages"] == 2
    assert len(list(tmp_path.glob("trackside.sqlite.corrupt-*"))) == 1


def test_alarms_committed_before_kill_9_survive(tmp_path):
    path = tmp_path / "s.sqlite"
    p = make_passage()
    writer = textwrap.dedent(f"""
        import sys, time
        from services.api.store import Store
        from tests.services.test_api_fixtures import make_alarm, make_passage, wheels
        store = Store({str(path)!r})
        p = make_passage()
        store.add_passage(p)
        for v in wheels(p, {{(1, "left"): ("urgent", 0.4), (2, "left"): ("watch", 0.05)}}):
            store.add_verdict(v)
            if v.alarm != "none":
                store.add_alarm(make_alarm(v))
        print("committed", flush=True)
        time.sleep(60)
    """)
    proc = subprocess.Popen([sys.executable, "-c", writer], stdout=subprocess.PIPE, text=True,
                            cwd=Path(__file__).parents[2])
    try:
        assert proc.stdout.readline().strip() == "committed"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    store = Store(path)
    rows, total = store.alarms(sort="worst")
    assert total == 2 and rows[0]["tier"] == "urgent"
    assert store.passage(p.passage_id) is not None and len(store.verdicts(p.passage_id)) == 4


def test_acknowledgements_and_config_changes_survive_a_rebuild_from_the_journal(tmp_path):
    key = "correct-horse-battery-staple"
    recorded = _two_recorded_passages(tmp_path)
    alarm_id = f"{recorded[1][0].passage_id}/2/right"
    path = tmp_path / "trackside.sqlite"
    with TestClient(create_app(path, api_key=key)) as c:
        assert c.post(f"/api/v1/alarms/{alarm_id}/ack", headers={"X-API-Key": key},
                      json={"operator": "J. Doe", "comment": "booked for re-profiling"}).status_code == 200
        version = c.post("/api/v1/sites/demo-site/config", headers={"X-API-Key": key}, json={
            "config": {"flat": {"min_speed_kmh": 5.0}}, "operator": "A. Smith", "comment": "slow trains"}).json()["version"]
    for f in tmp_path.glob("trackside.sqlite*"):
        if not f.name.endswith(".journal.jsonl"):
            f.unlink()
    with TestClient(create_app(path, api_key=key)) as c:
        alarm = c.get(f"/api/v1/alarms/{alarm_id}").json()
        assert (alarm["state"], alarm["acked_by"], alarm["ack_comment"]) == \
            ("acknowledged", "J. Doe", "booked for re-profiling")
        other = c.get(f"/api/v1/alarms/{recorded[0][0].passage_id}/2/right").json()
        assert other["state"] == "open"
        config = c.get("/api/v1/sites/demo-site/config").json()
        assert (config["version"], config["changed_by"], config["comment"]) == (version, "A. Smith", "slow trains")


def test_a_torn_last_journal_line_is_skipped_and_the_next_entry_kept(tmp_path):
    journal = Journal(tmp_path / "j.jsonl")
    journal.append({"kind": "ack", "alarm_id": "a"})
    with open(journal.path, "a") as f:
        f.write('{"kind": "ack", "alarm_')  # a crash mid-write
    journal.append({"kind": "ack", "alarm_id": "b"})
    assert [e["alarm_id"] for e in journal.entries()] == ["a", "b"]
