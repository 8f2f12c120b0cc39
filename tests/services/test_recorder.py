import numpy as np
import pytest

from schemas import frames
from schemas.frames import FrameBatch
from schemas.messages import Alarm
from services.recorder import (PassageRecorder, RecordingError, read_messages, read_metadata,
                               recover_unfinished)


def _raw(i):
    values = np.round((1527.0 + np.random.default_rng(i).normal(0, 1e-3, (50, 42))) * 1e5) / 1e5
    return frames.encode(FrameBatch("demo-site", "foot", 50 * i, 10_000_000 * i, 5000.0, 1, values))


def _frames(payloads: list[bytes]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every frame's sample index, time and values in the batches of the payloads, in order."""
    batches = [b for p in payloads for b in frames.decode_all(p)]
    return (np.concatenate([b.first_sample_index + np.arange(b.frame_count) for b in batches]),
            np.concatenate([b.frame_times_ns() for b in batches]),
            np.vstack([b.wavelengths_nm for b in batches]))


def _same_frames(a: list[bytes], b: list[bytes]) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(_frames(a), _frames(b), strict=True))


def test_a_finished_recording_reads_back_every_message_and_the_metadata(tmp_path):
    path = tmp_path / "p.mcap"
    r = PassageRecorder(path, {"trackside.software": {"version": "0.1.0"}})
    for i in range(20):
        r.add_raw("foot", 10_000_000 * i, _raw(i))
    alarm = Alarm(alarm_id="s/t/1/left", passage_id="s/t", site="s", axle_index=1, side="left",
                  tier="urgent", t_s=1.0, reason="flat 0.3 mm")
    r.add_model("/alarm", 10**9, alarm)
    assert not path.exists()  # only the .part exists until finished
    r.finish()
    msgs = list(read_messages(path))
    raw = [m.data for m in msgs if m.topic == "/raw/foot"]
    assert _same_frames(raw, [_raw(i) for i in range(20)]), "every frame back, in order, intact"
    assert len(raw) == 2, "10 ms batches joined to 0.1 s messages"
    assert [len(frames.decode_all(m)) for m in raw] == [1, 1], "each an exactly continuing run: one batch"
    assert Alarm.model_validate_json(msgs[-1].data) == alarm
    assert read_metadata(path)["trackside.software"]["version"] == "0.1.0"


def test_a_crashed_recording_is_recovered_at_start_up(tmp_path):
    path = tmp_path / "crash.mcap"
    r = PassageRecorder(path, {})
    for i in range(400):  # several 1 MiB chunks
        r.add_raw("foot", 10_000_000 * i, _raw(i))
    r._file.flush()
    r._file.close()  # the process died here: no summary, no footer
    with pytest.raises(RecordingError):
        list(read_messages(r.part_path))
    [recovered] = recover_unfinished(tmp_path)
    assert recovered == path
    msgs = list(read_messages(path, topics=["/raw/foot"]))
    kept = sum(b.frame_count for m in msgs for b in frames.decode_all(m.data)) // 50
    assert 0 < len(msgs) <= 40 and kept == 10 * len(msgs)
    assert _same_frames([m.data for m in msgs], [_raw(k) for k in range(kept)])  # complete chunks, in order
    assert read_metadata(path)["trackside.recovered"]["from"] == "crash.mcap.part"


def test_a_file_that_is_not_mcap_gives_a_clear_error(tmp_path):
    bad = tmp_path / "notes.mcap"
    bad.write_bytes(b"hello, this is not mcap" * 10)
    with pytest.raises(RecordingError, match="notes.mcap: not a readable MCAP file"):
        list(read_messages(bad))


def test_strain_preview_is_foxglove_plottable_json(tmp_path):
    import json

    from mcap.reader import make_reader

    path = tmp_path / "p.mcap"
    r = PassageRecorder(path, {})
    ids = [f"NF{i:02d}" for i in range(1, 43)]
    batch = frames.decode(_raw(3))
    base = np.nanmedian(batch.wavelengths_nm, axis=0)
    r.add_strain_preview(batch, ids, base, np.ones(42))
    r.finish()
    with open(path, "rb") as f:
        reader = make_reader(f)
        [(schema, channel, first), *rest] = list(reader.iter_messages(topics=["/strain/foot"]))
    assert len(rest) + 1 == 2  # 50 frames at 5 kHz averaged to 250 Hz
    assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
    js = json.loads(schema.data)
    assert js["type"] == "object" and set(js["properties"]) == set(ids)
    frame = json.loads(first.data)
    assert set(frame) == set(ids)
    assert all(v is None or isinstance(v, float) for v in frame.values())
