"""Frame batches: the interrogator's wavelength stream on the wire (`trackside.frames/1`).

One Zenoh put carries one batch of consecutive frames of one sampling group (about
10 ms of data).  All integers are little-endian.  Byte layout, version 1::

    offset  size  type      field
         0     4  bytes     magic b"TSFB"
         4     2  uint16    version (1)
         6     2  uint16    header_size: bytes before the values (multiple of 8)
         8     8  uint64    first_sample_index: index of the first frame on the group clock
        16     8  int64     t0_ns: time of the first frame, ns since the Unix epoch
        24     8  float64   rate_hz: nominal frame rate of the group
        32     4  uint32    frame_count (>= 1)
        36     2  uint16    sensor_count (>= 1): columns, in the layout's order for the group
        38     4  uint32    layout_id: CRC-32 of the canonical layout JSON the columns follow
        42     1  uint8     site_len
        43     1  uint8     group_len
        44  site_len        site name, UTF-8
         .  group_len       group name, UTF-8
         .  pad to header_size with zero bytes
    header_size  frame_count * sensor_count * 8   float64 wavelengths in nm, frame-major;
                                                  NaN where the interrogator lost the peak

The total size must equal ``header_size + 8 * frame_count * sensor_count`` exactly.

Recordings store the same header with magic ``b"TSFI"`` and the values as int32 in units
of 0.01 pm (1e-5 nm), ``-2**31`` for a lost peak: 4 bytes a value instead of 8, and zstd
compresses them about three times better.  :func:`encode_compact` uses it only when it
is lossless for that batch (every value an exact multiple of 0.01 pm, as interrogators
report them) and falls back to float64 otherwise, so a replay always sees the very values
the live services saw.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

MAGIC = b"TSFB"
MAGIC_COMPACT = b"TSFI"
_LOST = np.int32(-(2**31))
_UNITS_PER_NM = 1e5
VERSION = 1
_FIXED = struct.Struct("<4sHHQqdIHIBB")  # 44 bytes
MAX_FRAMES = 1_000_000
MAX_SENSORS = 4096


class FrameFormatError(ValueError):
    """A frame batch that does not follow `trackside.frames/1`."""


@dataclass(frozen=True, eq=False)
class FrameBatch:
    site: str
    group: str
    first_sample_index: int
    t0_ns: int
    rate_hz: float
    layout_id: int
    wavelengths_nm: np.ndarray  # array of shape (frame_count, sensor_count), float64

    @property
    def frame_count(self) -> int:
        return int(self.wavelengths_nm.shape[0])

    @property
    def sensor_count(self) -> int:
        return int(self.wavelengths_nm.shape[1])

    def frame_times_ns(self) -> np.ndarray:
        """Nominal time of every frame, from t0 and the rate."""
        return self.t0_ns + np.round(np.arange(self.frame_count) * (1e9 / self.rate_hz)).astype(np.int64)


def encode(batch: FrameBatch) -> bytes:
    return _encode(batch, MAGIC, np.ascontiguousarray(batch.wavelengths_nm, dtype="<f8"))


def encode_compact(batch: FrameBatch) -> bytes:
    """The recording form: int32 0.01 pm units when lossless, else the wire form."""
    values = np.asarray(batch.wavelengths_nm, dtype=np.float64)
    lost = np.isnan(values)
    units = np.round(np.where(lost, 0.0, values) * _UNITS_PER_NM)
    if np.all(np.abs(units) < 2**31 - 1) and np.array_equal(units / _UNITS_PER_NM, np.where(lost, 0.0, values)):
        ints = np.where(lost, _LOST, units.astype(np.int64)).astype("<i4")
        return _encode(batch, MAGIC_COMPACT, np.ascontiguousarray(ints))
    return encode(batch)


def _encode(batch: FrameBatch, magic: bytes, values: np.ndarray) -> bytes:
    if values.ndim != 2 or values.shape[0] < 1 or values.shape[1] < 1:
        raise FrameFormatError(f"wavelengths must be a non-empty 2-D array, got shape {values.shape}")
    site = batch.site.encode()
    group = batch.group.encode()
    if len(site) > 255 or len(group) > 255:
        raise FrameFormatError("site and group names must be at most 255 bytes")
    names = site + group
    header_size = -(-(_FIXED.size + len(names)) // 8) * 8
    head = _FIXED.pack(magic, VERSION, header_size, batch.first_sample_index, batch.t0_ns,
                       float(batch.rate_hz), values.shape[0], values.shape[1],
                       batch.layout_id & 0xFFFFFFFF, len(site), len(group))
    return head + names + bytes(header_size - _FIXED.size - len(names)) + values.tobytes()


def decode(payload: bytes, convert: bool = True) -> FrameBatch:
    """Parse one batch; raise :class:`FrameFormatError` saying what is wrong.

    ``convert=False`` leaves ``wavelengths_nm`` as stored (int32 0.01 pm units for the
    compact form, float64 nm otherwise): readers that join many batches convert the joined
    array once with :func:`to_nm`.
    """
    batch, end = _decode_at(payload, 0, convert)
    if end != len(payload):
        raise FrameFormatError(f"batch is {len(payload)} bytes, header announces {end}")
    return batch


def decode_all(payload: bytes, convert: bool = True) -> list[FrameBatch]:
    """Every batch of a payload holding one or more batches back to back (recordings join
    about 0.1 s of batches per message); ``convert`` as for :func:`decode`."""
    batches, offset = [], 0
    while offset < len(payload):
        batch, offset = _decode_at(payload, offset, convert)
        batches.append(batch)
    if not batches:
        raise FrameFormatError("empty payload: no batch in it")
    return batches


def _decode_at(payload: bytes, offset: int, convert: bool) -> tuple[FrameBatch, int]:
    """The batch starting at byte ``offset`` and the offset just after it."""
    available = len(payload) - offset
    if available < _FIXED.size:
        raise FrameFormatError(f"batch of {available} bytes is shorter than the {_FIXED.size}-byte header")
    (magic, version, header_size, first, t0_ns, rate, n_frames, n_sensors, layout_id,
     site_len, group_len) = _FIXED.unpack_from(payload, offset)
    if magic not in (MAGIC, MAGIC_COMPACT):
        raise FrameFormatError(f"bad magic {magic!r}, expected {MAGIC!r}")
    itemsize = 8 if magic == MAGIC else 4
    if version != VERSION:
        raise FrameFormatError(f"frame format version {version} is not supported (this build reads {VERSION})")
    if not (0 < n_frames <= MAX_FRAMES) or not (0 < n_sensors <= MAX_SENSORS):
        raise FrameFormatError(f"implausible batch shape {n_frames} frames x {n_sensors} sensors")
    if not (np.isfinite(rate) and rate > 0):
        raise FrameFormatError(f"rate_hz must be positive, got {rate}")
    if header_size % 8 or header_size < _FIXED.size + site_len + group_len:
        raise FrameFormatError(f"header_size {header_size} is inconsistent with the name lengths")
    size = header_size + itemsize * n_frames * n_sensors
    if available < size:
        raise FrameFormatError(f"batch is {available} bytes, header announces {size}")
    names = offset + _FIXED.size
    try:
        site = payload[names:names + site_len].decode()
        group = payload[names + site_len:names + site_len + group_len].decode()
    except UnicodeDecodeError:
        raise FrameFormatError("site or group name is not UTF-8") from None
    values = np.frombuffer(payload, dtype="<f8" if magic == MAGIC else "<i4", count=n_frames * n_sensors,
                           offset=offset + header_size).reshape(n_frames, n_sensors)
    if convert:
        values = to_nm(values)
    return FrameBatch(site=site, group=group, first_sample_index=first, t0_ns=t0_ns, rate_hz=rate,
                      layout_id=layout_id, wavelengths_nm=values), offset + size


def join_contiguous(payloads: list[bytes]) -> list[bytes]:
    """Encoded batches with every run that continues exactly joined into one batch.

    A batch continues the one before when it has the same magic, site, group, layout, rate
    and columns, its ``first_sample_index`` is the next one and its ``t0_ns`` is where the
    nominal rate puts that frame (``round(n * 1e9 / rate_hz)`` after the run's ``t0_ns``):
    then the joined batch decodes to the very same frames, indices and frame times, in
    one header instead of many.  Anything else (a gap, jitter, another group, a payload that
    does not parse) starts a new run and is kept as it came.
    """
    out: list[bytes] = []
    run: list[tuple[FrameBatch, bytes]] = []  # the run being joined: (batch, payload)
    frames_in_run = 0

    def close_run() -> None:
        if len(run) == 1:
            out.append(run[0][1])
        elif run:
            head = bytearray(run[0][1][:len(run[0][1]) - run[0][0].wavelengths_nm.nbytes])
            struct.pack_into("<I", head, 32, frames_in_run)  # frame_count, at offset 32
            out.append(bytes(head) + b"".join(p[len(p) - b.wavelengths_nm.nbytes:] for b, p in run))
        run.clear()

    for payload in payloads:
        try:
            batch, end = _decode_at(payload, 0, convert=False)
        except FrameFormatError:
            batch, end = None, -1
        if batch is None or end != len(payload):
            close_run()
            out.append(payload)
            continue
        if run:
            first, first_payload = run[0]
            continues = (payload[:4] == first_payload[:4]
                         and (batch.site, batch.group, batch.layout_id, batch.rate_hz, batch.sensor_count)
                         == (first.site, first.group, first.layout_id, first.rate_hz, first.sensor_count)
                         and batch.first_sample_index == first.first_sample_index + frames_in_run
                         and batch.t0_ns == first.t0_ns + round(frames_in_run * 1e9 / first.rate_hz)
                         and frames_in_run + batch.frame_count <= MAX_FRAMES)
            if not continues:
                close_run()
        if not run:
            frames_in_run = 0
        run.append((batch, payload))
        frames_in_run += batch.frame_count
    close_run()
    return out


def to_nm(stored: np.ndarray) -> np.ndarray:
    """Wavelengths in nm from values as stored: int32 0.01 pm units (lost = ``-2**31``), or float64 nm."""
    if stored.dtype.kind == "f":
        return stored
    return np.where(stored == _LOST, np.nan, stored / _UNITS_PER_NM)


def mismatch_with_layout(batch: FrameBatch, layout) -> str | None:
    """Why ``batch`` cannot belong to ``layout`` (a :class:`schemas.layout.Layout`), or None."""
    if batch.site != layout.site:
        return f"batch from site {batch.site!r}, expected {layout.site!r}"
    if batch.layout_id != layout.layout_id():
        return f"batch made for layout {batch.layout_id}, running layout {layout.layout_id()}"
    names = [g.name for g in layout.groups]
    if batch.group not in names:
        return f"unknown group {batch.group!r} (layout has {names})"
    expected = len(layout.sensors_in(batch.group))
    if batch.sensor_count != expected:
        return f"group {batch.group!r} batch has {batch.sensor_count} sensors, layout has {expected}"
    if batch.rate_hz != layout.group(batch.group).rate_hz:
        return f"group {batch.group!r} batch at {batch.rate_hz} Hz, layout says {layout.group(batch.group).rate_hz} Hz"
    return None
