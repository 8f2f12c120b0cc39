"""Two simulated sites, two detector workers serving both, one API: every passage reported
exactly once, and a worker killed with SIGKILL during a passage loses nothing."""

import pytest
from mcap.reader import make_reader

from schemas import keys
from services.recorder import read_metadata
from services.workers import rendezvous_owner
from tests.conftest import wait_until
from tests.integration.harness import (FLAT_WHEEL, Bus, flagged_wheels, raw_coverage, stored_passages,
                                       train_scenario, wheels_of)

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

SITES = ("site-a", "site-b")
TRAINS_PER_SITE = 2
WORKERS = ("worker-1", "worker-2")


def _recording_topics(path):
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        return {c.topic: summary.statistics.channel_message_counts.get(cid, 0)
                for cid, c in summary.channels.items()}


def test_two_sites_two_workers_each_passage_once_and_a_killed_owner_is_taken_over(tmp_path):
    bus = Bus(tmp_path)
    try:
        layouts = {site: bus.layout_file(site) for site in SITES}
        bus.start_api()
        for w in WORKERS:
            bus.start_worker(w, list(layouts.values()))
        for i, site in enumerate(SITES):
            bus.start(f"segment-{site}", "segment", "--layout", str(layouts[site]))
            scenario = bus.scenario_file(f"scenario-{site}", train_scenario(TRAINS_PER_SITE, 10.0, seed=11 + i))
            bus.start(f"sim-{site}", "sim", "--layout", str(layouts[site]), "--scenario", str(scenario),
                      "--wait-for", "segment", "--wait-for", "detect")

        # Kill the owner of the first passage of site-a one second into it (claims have settled).
        first = wait_until(lambda: [p for p in bus.passage_starts() if p.startswith("site-a/")], 120)
        assert first, "no passage started at site-a"
        victim_passage = first[0]
        victim = rendezvous_owner(victim_passage, WORKERS)
        wait_until(lambda: False, 1.0)
        bus.kill9(victim)

        expected = TRAINS_PER_SITE * len(SITES)
        with bus.api() as http:
            def all_reported():
                stored = {s: stored_passages(http, s) for s in SITES}
                complete = sum(len(wheels_of(r)) == 8 for reports in stored.values() for r in reports.values())
                return stored if complete == expected else None

            stored = wait_until(all_reported, 180, poll_s=1.0)
            assert stored, ({s: list(stored_passages(http, s)) for s in SITES}, bus.log("worker-1")[-3000:],
                            bus.log("worker-2")[-3000:])
        for site in SITES:
            assert len(stored[site]) == TRAINS_PER_SITE
            for pid, report in stored[site].items():
                assert sorted(wheels_of(report)) == sorted(set(wheels_of(report))), "duplicate wheel rows"
                assert flagged_wheels(report) == {FLAT_WHEEL}, pid
        assert victim_passage in stored["site-a"]

        published = bus.verdict_publications()
        assert len(published) == 8 * expected
        assert set(published.values()) == {1}, "a verdict was published twice"

        # Verdicts go out before their file is finished; the recording index comes after it.
        assert wait_until(lambda: len({r["passage_id"] for r in bus.recording_index()}) >= expected, 60)
        recordings = sorted((bus.data_dir / "recordings").rglob("*.mcap"))
        assert len(recordings) == expected, recordings
        for path in recordings:
            assert _recording_topics(path).get("/verdict") == 8, path
            coverage = raw_coverage(path)
            assert set(coverage) == {"foot", "web"} and all(missing == 0 for _got, missing in coverage.values()), \
                (path, coverage)

        [taken_over] = [p for p in recordings if p.name == f"site-a_{keys.passage_key(victim_passage)}.mcap"]
        assert read_metadata(taken_over)["trackside.software"]["worker"] != victim

        # The killed worker comes back: its spool is cleared, nothing is recorded twice.
        bus.start_worker(victim, list(layouts.values()))
        assert wait_until(lambda: bus.log(victim).count("detector worker") == 2, 60)
        assert sorted((bus.data_dir / "recordings").rglob("*.mcap")) == recordings
        assert not list(bus.data_dir.rglob("*.part"))
        assert not list((bus.data_dir / "spool").rglob(f"{victim}/*"))
    finally:
        bus.close()
