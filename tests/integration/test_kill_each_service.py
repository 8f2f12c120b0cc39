"""SIGKILL of each service in turn (worker, segmentation, API) during a passage, then a
restart: no recorded raw data lost, every fully received passage gets its verdicts, and the
API's store agrees with the recordings on disk."""

import pytest

from schemas import keys
from services.recorder import read_metadata, read_messages
from services.workers import rendezvous_owner
from tests.conftest import wait_until
from tests.integration.harness import (FLAT_WHEEL, Bus, flagged_wheels, raw_coverage, stored_passages,
                                       train_scenario, wheels_of)

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

SITE = "site-a"
WORKERS = ("worker-1", "worker-2")
MAX_PASSAGE_S = 20.0


def _verdict_count(path) -> int:
    return sum(1 for _m in read_messages(path, topics=["/verdict"]))


def test_kill_each_service_during_a_passage_and_restart(tmp_path):
    bus = Bus(tmp_path, watch_verdicts=False)
    layout = bus.layout_file(SITE)
    worker_args = ("--max-passage-s", str(MAX_PASSAGE_S))

    def nth_start(n: int) -> str:
        starts = wait_until(lambda: len(bus.passage_starts()) >= n and bus.passage_starts(), 120)
        assert starts and len(starts) >= n, f"passage {n} never started"
        wait_until(lambda: False, 1.0)  # one second into the passage: claims settled, files open
        return starts[n - 1]

    try:
        bus.start_api()
        for w in WORKERS:
            bus.start_worker(w, [layout], *worker_args)
        bus.start("segment", "segment", "--layout", str(layout))
        scenario = bus.scenario_file("scenario", train_scenario(4, 14.0, seed=21))
        bus.start("sim", "sim", "--layout", str(layout), "--scenario", str(scenario),
                  "--wait-for", "segment", "--wait-for", "detect")

        # Passage 1: its owner dies; the other worker finishes it. The dead one restarts.
        p1 = nth_start(1)
        victim = rendezvous_owner(p1, WORKERS)
        bus.kill9(victim)
        wait_until(lambda: False, 2.0)
        bus.start_worker(victim, [layout], *worker_args)

        # Passage 2: the segmentation dies, so its end never comes: finished after MAX_PASSAGE_S.
        p2 = nth_start(2)
        bus.kill9("segment")
        wait_until(lambda: False, 3.0)  # the train has left before the new segmenter listens
        bus.start("segment", "segment", "--layout", str(layout))

        # Passage 3: the API dies and stays down until the passage is recorded.
        p3 = nth_start(3)
        bus.kill9("api")
        assert wait_until(lambda: any(r["passage_id"] == p3 for r in bus.recording_index()), 60)
        bus.start_api()

        assert wait_until(lambda: bus.procs["sim"].poll() == 0, 180), "the scenario did not end"
        assert wait_until(lambda: len({r["passage_id"] for r in bus.recording_index()}) >= 4
                          and not any(bus.data_dir.rglob("*.part")), 60), bus.recording_index()
        starts = bus.passage_starts()
        assert len(starts) == 4, starts
        p4 = starts[3]
        with bus.api() as http:
            fully_received = {p1, p3, p4}
            stored = wait_until(lambda: (lambda s: s if all(len(wheels_of(s.get(p, {}))) == 8
                                                            for p in fully_received) else None)(
                                    stored_passages(http, SITE)), 60, poll_s=1.0)
            assert stored, (stored_passages(http, SITE), bus.log("api")[-2000:])
            assert set(stored) == fully_received
            for pid in fully_received:
                assert sorted(wheels_of(stored[pid])) == sorted(set(wheels_of(stored[pid])))
                assert flagged_wheels(stored[pid]) == {FLAT_WHEEL}, pid
            api_recordings = {r["passage_id"]: r for r in http.get("/api/v1/recordings").json()}

        files = {f.name: f for f in (bus.data_dir / "recordings").rglob("*.mcap")}
        assert set(files) == {f"{SITE}_{keys.passage_key(p)}.mcap" for p in (p1, p2, p3, p4)}
        assert set(api_recordings) == {p1, p2, p3, p4}
        for name, path in files.items():
            coverage = raw_coverage(path)
            assert set(coverage) == {"foot", "web"}, name
            assert all(missing == 0 for _got, missing in coverage.values()), (name, coverage)
        incomplete = files[f"{SITE}_{keys.passage_key(p2)}.mcap"]
        assert _verdict_count(incomplete) == 0
        assert "no passage end" in read_metadata(incomplete)["trackside.incomplete"]["reason"]
        for p in (p1, p3, p4):
            assert _verdict_count(files[f"{SITE}_{keys.passage_key(p)}.mcap"]) == 8
        assert not [f for f in (bus.data_dir / "spool").rglob("*") if f.is_file()]
        # The restarted worker joined without restarting the other and took part in every later passage.
        assert wait_until(lambda: bus.counters("detect", victim).get("passages_claimed") == 3, 10), \
            bus.counters("detect", victim)
    finally:
        bus.close()
