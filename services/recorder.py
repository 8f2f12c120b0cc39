"""MCAP files, one per passage: writing, crash recovery and reading back.

A file is written as ``<name>.mcap.part`` and renamed to ``<name>.mcap`` only after
``finish()`` wrote its summary, so an unfinished file is always recognisable.  At start-up
:func:`recover_unfinished` re-writes the complete chunks of every ``.part`` file into a
finished file and says in the log what was lost.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer
import numpy as np
from pydantic import BaseModel

from schemas import recording as rec
from schemas import frames
from schemas.frames import FrameBatch

logger = logging.getLogger(__name__)


# Raw batches (~10 ms each) joined into one MCAP message: log times of its first and last
# batch at most this far apart, and no more than RAW_GAP_NS between neighbours.
RAW_MESSAGE_SPAN_S = 0.1
RAW_GAP_NS = 50_000_000


class RecordingError(Exception):
    """A file that is not a readable Trackside recording; the message names file and problem."""


class PassageRecorder:
    """Writes one passage's MCAP file; registers schemas and channels on first use."""

    def __init__(self, path: Path, metadata: dict[str, dict]):
        self.final_path = Path(path)
        self.part_path = self.final_path.with_name(self.final_path.name + ".part")
        self.final_path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.part_path, "wb")
        self._writer = Writer(self._file, compression=CompressionType.ZSTD, chunk_size=1 << 20)
        self._writer.start(profile=rec.RECORDING_PROFILE, library="trackside")
        self._channels: dict[str, int] = {}
        self._raw_pending: dict[str, list] = {}  # group -> [first log time, last log time, batches]
        self._sequence = 0
        self.finished = False
        for name, data in metadata.items():
            self.add_metadata(name, data)

    def add_metadata(self, name: str, data: dict) -> None:
        """A metadata record; values that are not strings are stored as JSON."""
        self._writer.add_metadata(name, {k: json.dumps(v) if not isinstance(v, str) else v
                                         for k, v in data.items()})

    def _channel(self, topic: str, encoding: str, schema_name: str | None, schema: dict | None) -> int:
        if topic not in self._channels:
            schema_id = 0
            if schema_name is not None:
                schema_id = self._writer.register_schema(
                    name=schema_name, encoding=SchemaEncoding.JSONSchema,
                    data=json.dumps(schema).encode())
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding=encoding, schema_id=schema_id)
        return self._channels[topic]

    def _add(self, channel_id: int, log_time_ns: int, data: bytes) -> None:
        self._sequence += 1
        self._writer.add_message(channel_id=channel_id, log_time=log_time_ns,
                                 publish_time=log_time_ns, sequence=self._sequence, data=data)

    def add_raw(self, group: str, log_time_ns: int, batch_bytes: bytes) -> None:
        """One raw batch; consecutive batches of a group are joined into one message of up to
        :data:`RAW_MESSAGE_SPAN_S` (a gap or a step back in time starts a new one), so readers
        handle ten times fewer records.  A crash loses no more by this: the chunk being built
        (about a second of data) is in memory until written anyway."""
        pending = self._raw_pending.get(group)
        if pending is not None:
            first_ns, last_ns, _ = pending
            if not 0 <= log_time_ns - last_ns <= RAW_GAP_NS or log_time_ns - first_ns >= RAW_MESSAGE_SPAN_S * 1e9:
                self._flush_raw(group)
        first_ns, _, batches = self._raw_pending.setdefault(group, [log_time_ns, log_time_ns, []])
        self._raw_pending[group][1] = log_time_ns
        batches.append(batch_bytes)

    def _flush_raw(self, group: str) -> None:
        first_ns, _last_ns, batches = self._raw_pending.pop(group)
        cid = self._channel(rec.raw_topic(group), rec.RAW_ENCODING, None, None)
        # Exactly continuing batches become one (one header to parse on replay, not ten).
        self._add(cid, first_ns, b"".join(frames.join_contiguous(batches)))

    def add_model(self, topic: str, log_time_ns: int, model: BaseModel) -> None:
        cid = self._channels.get(topic)
        if cid is None:  # a model's JSON Schema costs milliseconds: built once per channel
            schema_name = getattr(model, "schema_", None) or type(model).__name__
            cid = self._channel(topic, MessageEncoding.JSON, schema_name,
                                type(model).model_json_schema(by_alias=True))
        self._add(cid, log_time_ns, model.model_dump_json(by_alias=True).encode())

    def add_json(self, topic: str, log_time_ns: int, schema_name: str, data: dict,
                 schema: dict | None = None) -> None:
        cid = self._channel(topic, MessageEncoding.JSON, schema_name,
                            schema or {"type": "object", "title": schema_name})
        self._add(cid, log_time_ns, json.dumps(data, allow_nan=False).encode())

    def add_strain_preview(self, batch: FrameBatch, sensor_ids: list[str], baseline_nm: np.ndarray,
                           k_pm_per_ue: np.ndarray) -> None:
        """Strain of one batch as one JSON message per frame (averaged down to
        ``PREVIEW_MAX_RATE_HZ``), so Foxglove's plot panel can draw ``/strain/<group>.<sensor id>``."""
        factor = max(1, round(batch.rate_hz / rec.PREVIEW_MAX_RATE_HZ))
        strain = (batch.wavelengths_nm - baseline_nm) * 1000.0 / k_pm_per_ue
        n = strain.shape[0] // factor * factor
        if n == 0:
            return
        with np.errstate(invalid="ignore"):
            rows = np.nanmean(strain[:n].reshape(-1, factor, strain.shape[1]), axis=1) if factor > 1 \
                else strain[:n]
        rows = np.round(rows, 2)
        times = batch.frame_times_ns()[:n:factor]
        topic = rec.preview_topic(batch.group)
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._channel(topic, MessageEncoding.JSON, "trackside.strain_preview/1",
                                rec.preview_schema(sensor_ids))
        for t, row in zip(times, rows.tolist()):
            data = {sid: (None if v != v else v) for sid, v in zip(sensor_ids, row)}
            self._add(cid, int(t), json.dumps(data, allow_nan=False).encode())

    def finish(self) -> Path:
        if not self.finished:
            for group in list(self._raw_pending):
                self._flush_raw(group)
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            os.replace(self.part_path, self.final_path)
            self.finished = True
        return self.final_path


@dataclass
class RecordedMessage:
    topic: str
    log_time_ns: int
    data: bytes


def recorded_topics(path: Path) -> set[str]:
    """Topics of a finished file's channels (from its summary section)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except FileNotFoundError:
        raise RecordingError(f"{path}: no such file") from None
    except (McapError, ValueError, EOFError, MemoryError) as err:
        raise RecordingError(f"{path}: not a readable MCAP file ({type(err).__name__}: {err})") from None
    if summary is None:
        raise RecordingError(f"{path}: no summary section (an unfinished file? start a detector worker "
                             "on its data directory to recover it)")
    return {c.topic for c in summary.channels.values()}


def read_messages(path: Path, topics: list[str] | None = None,
                  start_ns: int | None = None, end_ns: int | None = None,
                  log_time_order: bool = True) -> Iterator[RecordedMessage]:
    """Messages of a finished file (``[start_ns, end_ns)`` when given), in log-time order or,
    cheaper, in the order they were written."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            for _schema, channel, message in reader.iter_messages(
                    topics=topics, starting_at=start_ns, ending_before=end_ns, log_time_order=log_time_order):
                yield RecordedMessage(channel.topic, message.log_time, message.data)
    except FileNotFoundError:
        raise RecordingError(f"{path}: no such file") from None
    except (McapError, ValueError, EOFError, MemoryError) as err:
        raise RecordingError(f"{path}: not a readable MCAP file ({type(err).__name__}: {err})") from None


def read_metadata(path: Path) -> dict[str, dict]:
    """Metadata records of a Trackside recording; refuses other profiles and newer versions."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            profile = reader.get_header().profile
            if profile != rec.RECORDING_PROFILE:
                family, _, version = profile.rpartition("/")
                if family == rec.RECORDING_PROFILE.rpartition("/")[0]:
                    raise RecordingError(f"{path}: recording format {profile} is newer than this software "
                                         f"reads ({rec.RECORDING_PROFILE})")
                raise RecordingError(f"{path}: not a Trackside recording (MCAP profile {profile!r})")
            out = {}
            for m in reader.iter_metadata():
                out[m.name] = {k: _maybe_json(v) for k, v in m.metadata.items()}
            return out
    except FileNotFoundError:
        raise RecordingError(f"{path}: no such file") from None
    except (McapError, ValueError, EOFError, MemoryError) as err:
        raise RecordingError(f"{path}: not a readable MCAP file ({type(err).__name__}: {err})") from None


def _maybe_json(value: str):
    try:
        return json.loads(value)
    except json.JSONDecodeError:
        return value


def recover_unfinished(directory: Path) -> list[Path]:
    """Turn every ``*.mcap.part`` left by a crash into a finished ``*.mcap`` holding its
    complete chunks; the log says how many messages were saved.  Returns the new files."""
    recovered = []
    for part in sorted(Path(directory).rglob("*.mcap.part")):
        target = part.with_name(part.name[: -len(".part")])
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        messages: list[Message] = []
        metadata: list[Metadata] = []
        error = None
        with open(part, "rb") as f:
            try:
                for record in StreamReader(f, skip_magic=False).records:
                    if isinstance(record, Schema):
                        schemas[record.id] = record
                    elif isinstance(record, Channel):
                        channels[record.id] = record
                    elif isinstance(record, Message):
                        messages.append(record)
                    elif isinstance(record, Metadata):
                        metadata.append(record)
            except (McapError, EOFError, ValueError, MemoryError) as err:
                error = err
        with open(target, "wb") as out:
            writer = Writer(out, compression=CompressionType.ZSTD)
            writer.start(profile=rec.RECORDING_PROFILE, library="trackside-recover")
            for m in metadata:
                writer.add_metadata(m.name, m.metadata)
            schema_ids = {sid: writer.register_schema(s.name, s.encoding, s.data) for sid, s in schemas.items()}
            channel_ids = {cid: writer.register_channel(c.topic, c.message_encoding,
                                                        schema_ids.get(c.schema_id, 0), c.metadata)
                           for cid, c in channels.items()}
            for m in messages:
                if m.channel_id in channel_ids:
                    writer.add_message(channel_ids[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
            writer.add_metadata("trackside.recovered", {"from": part.name, "messages": str(len(messages)),
                                                       "reason": str(error or "not finished")})
            writer.finish()
        part.unlink()
        logger.warning("recovered unfinished recording %s: %d messages in complete chunks kept; "
                       "the open chunk at the crash is lost (%s)", target, len(messages), error or "no footer")
        recovered.append(target)
    return recovered
