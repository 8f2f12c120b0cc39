import dataclasses

import numpy as np
import pytest

from schemas import frames
from schemas.frames import FrameBatch, FrameFormatError


def _batch(n=50, k=42):
    rng = np.random.default_rng(7)
    values = 1527.0 + rng.normal(0, 1e-3, (n, k))
    values[min(3, n - 1), min(5, k - 1)] = np.nan
    return FrameBatch(site="demo-site", group="foot", first_sample_index=123_456, t0_ns=1_765_000_000_123_456_789,
                      rate_hz=5000.0, layout_id=3180380020, wavelengths_nm=values)


def test_round_trip_keeps_every_field_and_value_bit_exactly():
    batch = _batch()
    back = frames.decode(frames.encode(batch))
    assert (back.site, back.group, back.first_sample_index, back.t0_ns, back.rate_hz, back.layout_id) == (
        batch.site, batch.group, batch.first_sample_index, batch.t0_ns, batch.rate_hz, batch.layout_id)
    assert back.wavelengths_nm.tobytes() == batch.wavelengths_nm.tobytes()  # NaN included


def test_header_is_8_byte_aligned_and_size_is_exact():
    payload = frames.encode(_batch(n=10, k=24))
    header_size = int.from_bytes(payload[6:8], "little")
    assert header_size % 8 == 0
    assert len(payload) == header_size + 10 * 24 * 8


@pytest.mark.parametrize("mutate, message", [
    (lambda p: b"XXXX" + p[4:], "bad magic"),
    (lambda p: p[:4] + (2).to_bytes(2, "little") + p[6:], "version 2 is not supported"),
    (lambda p: p[:-8], "header announces"),
    (lambda p: p + b"\0" * 8, "header announces"),
    (lambda p: p[:20], "shorter than"),
    (lambda p: p[:32] + (0).to_bytes(4, "little") + p[36:], "implausible batch shape"),
    (lambda p: p[:32] + (10**9).to_bytes(4, "little") + p[36:], "implausible batch shape"),
    (lambda p: p[:24] + np.float64(-5).tobytes() + p[32:], "rate_hz must be positive"),
])
def test_malformed_batches_are_refused_with_a_reason(mutate, message):
    with pytest.raises(FrameFormatError, match=message):
        frames.decode(mutate(frames.encode(_batch())))


def test_random_bytes_never_raise_anything_but_frame_format_error():
    rng = np.random.default_rng(1)
    good = frames.encode(_batch(n=5, k=3))
    for _ in range(2000):
        n = int(rng.integers(0, 200))
        payload = bytes(rng.integers(0, 256, n, dtype=np.uint8))
        if rng.random() < 0.5:  # keep a valid-looking prefix so deeper checks are reached
            payload = good[: int(rng.integers(0, len(good)))] + payload
        try:
            frames.decode(payload)
        except FrameFormatError:
            pass


def test_frame_times_follow_the_rate():
    t = _batch(n=5).frame_times_ns()
    assert np.all(np.diff(t) == 200_000)


def test_compact_recording_form_is_lossless_and_half_the_size():
    batch = _batch()
    quantised = FrameBatch(batch.site, batch.group, batch.first_sample_index, batch.t0_ns, batch.rate_hz,
                           batch.layout_id, np.round(batch.wavelengths_nm * 1e5) / 1e5)
    compact = frames.encode_compact(quantised)
    assert compact[:4] == b"TSFI"
    assert len(compact) < 0.55 * len(frames.encode(quantised))
    back = frames.decode(compact)
    assert back.wavelengths_nm.tobytes() == quantised.wavelengths_nm.tobytes()


def test_compact_form_falls_back_to_float64_when_it_would_lose_precision():
    batch = _batch()  # full-precision noise: not multiples of 0.01 pm
    stored = frames.encode_compact(batch)
    assert stored[:4] == b"TSFB"
    assert frames.decode(stored).wavelengths_nm.tobytes() == batch.wavelengths_nm.tobytes()


def test_batches_joined_back_to_back_decode_one_by_one():
    first, second = _batch(), _batch()
    joined = frames.encode_compact(first) + frames.encode(second)
    back = frames.decode_all(joined)
    assert len(back) == 2
    assert np.array_equal(back[0].wavelengths_nm, first.wavelengths_nm, equal_nan=True)
    assert np.array_equal(back[1].wavelengths_nm, second.wavelengths_nm, equal_nan=True)
    with pytest.raises(frames.FrameFormatError, match="header announces"):
        frames.decode_all(joined[:-5])
    with pytest.raises(frames.FrameFormatError, match="header announces"):
        frames.decode(joined)


def _stream(batches: int = 6, frames_each: int = 50, rate_hz: float = 5000.0) -> list[FrameBatch]:
    """Consecutive batches of one group, each on the exact nominal clock, values to 0.01 pm."""
    rng = np.random.default_rng(3)
    out = []
    for i in range(batches):
        values = np.round(1527.0 + rng.normal(0, 1e-3, (frames_each, 42)), 5)
        values[i, i] = np.nan
        out.append(FrameBatch(site="demo-site", group="foot", first_sample_index=1000 + i * frames_each,
                              t0_ns=1_765_000_000_000_000_000 + round(i * frames_each * 1e9 / rate_hz),
                              rate_hz=rate_hz, layout_id=3180380020, wavelengths_nm=values))
    return out


def _frames_of(payloads: list[bytes]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every frame's sample index, nominal time and values, over all batches of the payloads."""
    batches = [b for p in payloads for b in frames.decode_all(p)]
    return (np.concatenate([b.first_sample_index + np.arange(b.frame_count) for b in batches]),
            np.concatenate([b.frame_times_ns() for b in batches]),
            np.vstack([b.wavelengths_nm for b in batches]))


def test_joining_contiguous_batches_keeps_every_frame_index_time_and_value():
    payloads = [frames.encode_compact(b) for b in _stream()]
    joined = frames.join_contiguous(payloads)
    assert len(joined) == 1
    for before, after in zip(_frames_of(payloads), _frames_of(joined)):
        assert np.array_equal(before, after, equal_nan=True)


def test_a_gap_a_jittered_clock_or_another_form_starts_a_new_batch():
    stream = _stream()
    gap = dataclasses.replace(stream[2], first_sample_index=stream[2].first_sample_index + 1)
    jitter = dataclasses.replace(stream[4], t0_ns=stream[4].t0_ns + 1000)
    payloads = [frames.encode_compact(b) for b in (stream[0], stream[1], gap, stream[3])]
    payloads += [frames.encode_compact(jitter), frames.encode(stream[5]), b"not a batch"]
    joined = frames.join_contiguous(payloads)
    # runs: [0 1] [gap] [3] [jitter] [5 in float64] [junk kept as it came]
    assert [len(frames.decode_all(p)) if p != b"not a batch" else 0 for p in joined] == [1, 1, 1, 1, 1, 0]
    assert joined[-1] == b"not a batch" and joined[1] == payloads[2]
    for before, after in zip(_frames_of(payloads[:-1]), _frames_of(joined[:-1])):
        assert np.array_equal(before, after, equal_nan=True)
