"""Passage ownership by rendezvous hashing, and what a restarted worker does with the spool
files of dead workers."""

from collections import Counter

import json

import pytest

from schemas.layout import hybrid_layout, parse_layout
from services import cli
from services.detect import DetectService
from services.recorder import PassageRecorder, read_metadata
from services.workers import RawSpool, recover_dead_spools, rendezvous_owner

PASSAGES = [f"site-a/2026-12-13T08:{m:02d}:{s:02d}.000Z" for m in range(60) for s in range(0, 60, 3)]


def test_every_worker_computes_the_same_owner_whatever_the_order():
    for pid in PASSAGES[:50]:
        assert rendezvous_owner(pid, ["w1", "w2", "w3"]) == rendezvous_owner(pid, ["w3", "w1", "w2"])
    assert rendezvous_owner(PASSAGES[0], []) is None


def test_passages_spread_evenly_and_a_dead_worker_moves_only_its_own():
    workers = ["w1", "w2", "w3"]
    owners = {pid: rendezvous_owner(pid, workers) for pid in PASSAGES}
    share = Counter(owners.values())
    assert all(abs(n / len(PASSAGES) - 1 / 3) < 0.05 for n in share.values()), share
    after = {pid: rendezvous_owner(pid, ["w1", "w3"]) for pid in PASSAGES}
    moved = {pid for pid in PASSAGES if after[pid] != owners[pid]}
    assert moved == {pid for pid, w in owners.items() if w == "w2"}


def _spool_file(folder, name):
    """A finished spool file, as a worker leaves it when killed between finishing and moving it."""
    rec = PassageRecorder(folder / name, {"trackside.software": {"version": "test"}})
    rec.add_raw("foot", 1, b"\x01" * 64)
    return rec.finish()


def test_dead_workers_spools_are_cleared_or_kept_where_nobody_finished_the_passage(tmp_path):
    spool, recordings = tmp_path / "spool", tmp_path / "recordings"

    def final(name):
        return recordings / name

    finished_elsewhere = _spool_file(spool / "dead-1", "site-a_20261213T080000000Z.mcap")
    final(finished_elsewhere.name).parent.mkdir(parents=True)
    final(finished_elsewhere.name).write_bytes(b"the complete file")
    orphan = _spool_file(spool / "dead-1", "site-a_20261213T090000000Z.mcap")
    live = _spool_file(spool / "alive-1", "site-a_20261213T100000000Z.mcap")

    moved = recover_dead_spools(spool, recordings, {"alive-1"}, final)

    assert moved == [final(orphan.name)]
    assert final(finished_elsewhere.name).read_bytes() == b"the complete file"
    assert read_metadata(final(orphan.name))["trackside.software"]["version"] == "test"
    assert not (spool / "dead-1").exists()
    assert live.exists(), "a live worker's spool is never touched"


def test_a_crashed_spool_is_recovered_into_a_finished_recording(tmp_path):
    spool, recordings = tmp_path / "spool", tmp_path / "recordings"
    part = PassageRecorder(spool / "dead-2" / "site-a_20261213T080000000Z.mcap", {"trackside.software": {"v": "1"}})
    part._file.flush()  # SIGKILL here: header and metadata on disk, no summary, still .part
    moved = recover_dead_spools(spool, recordings, set(), lambda name: recordings / name)
    assert [p.name for p in moved] == ["site-a_20261213T080000000Z.mcap"]
    assert "trackside.recovered" in read_metadata(moved[0])


def test_a_worker_refuses_two_layouts_of_one_site(tmp_path):
    layout = parse_layout(hybrid_layout(site="site-a"))
    with pytest.raises(ValueError, match="one layout per site"):
        DetectService([layout, layout], ["tcp/127.0.0.1:9"], tmp_path)


def test_detect_command_says_what_is_wrong_with_its_sites(tmp_path, capsys):
    path = tmp_path / "layout.json"
    path.write_text(json.dumps(hybrid_layout(site="site-a")))
    code = cli.main(["detect", "--layout", str(path), "--layout", str(path), "--data-dir", str(tmp_path),
                     "--connect", "tcp/127.0.0.1:9"])
    assert code == 2
    assert "one layout per site" in capsys.readouterr().err


def test_raw_spool_gives_back_every_batch_in_order_and_deletes_its_file(tmp_path):
    spool = RawSpool(tmp_path / "spool" / "w1" / "site-a_20261213T080000000Z.raw")
    payloads = [bytes([i]) * (i * 100) for i in range(1, 6)]
    for p in payloads[:3]:
        spool.append(p)
    assert list(spool) == payloads[:3]
    for p in payloads[3:]:
        spool.append(p)  # appending after a read-back continues the file
    assert list(spool) == payloads
    spool.delete()
    assert not spool.path.exists()


def test_spool_reader_resumes_where_it_stopped_while_the_spool_grows(tmp_path):
    """The owner copies a passage's spooled margin into its file a few batches at a time."""
    spool = RawSpool(tmp_path / "site-a_20261213T080000000Z.raw")
    payloads = [bytes([i]) * (7 * i + 1) for i in range(10)]
    for p in payloads[:6]:
        spool.append(p)
    reader = spool.reader()
    assert reader.take(4) == payloads[:4]
    assert reader.pending == 2
    for p in payloads[6:]:
        spool.append(p)
    assert reader.take(3) == payloads[4:7]
    assert reader.take() == payloads[7:]
    assert reader.pending == 0 and reader.take() == []
    reader.close()
    spool.delete()
