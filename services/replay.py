"""Audit replay: run segmentation and the detectors again on a passage's recorded raw
frames, under the recorded (or a new) configuration, and diff the verdicts."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.detect import DetectorConfig, SiteState
from schemas import frames
from schemas import recording as rec
from schemas.layout import LayoutError, parse_layout
from schemas.messages import PassageRecord, PassageStarted, WheelVerdict
from services.offline import run_pipeline
from services.recorder import RecordingError, read_messages, read_metadata, recorded_topics
from services.runtime import SOFTWARE_VERSION

_COMPARED = ("alarm", "flat", "polygon", "static_load_kN", "peak_dynamic_load_kN", "dynamic_ratio")
# Estimates this close are the same verdict computed by another build's arithmetic (sums in
# another order, 1e-13, carried through the detectors' thresholds and fits to a few 1e-6):
# a hundred times finer than any figure is reported to
ESTIMATES_REL = 1e-4


@dataclass
class ReplayDiff:
    file: Path
    recorded: dict[tuple[int, str], WheelVerdict]
    replayed: dict[tuple[int, str], WheelVerdict]
    differences: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    # largest relative difference of the numbers, when every difference is only in numbers that close
    estimates_rel: float | None = None

    @property
    def identical(self) -> bool:
        return not self.differences

    def render(self) -> str:
        head = "\n".join([f"{self.file}: {len(self.recorded)} recorded verdicts, {len(self.replayed)} replayed",
                          *self.notes])
        if self.identical:
            return head + "\nidentical: every wheel gets the same verdict"
        tail = ([f"same verdicts: only estimates differ, by at most {self.estimates_rel:.1e} relative "
                 "(another build's arithmetic, far below the precision they are reported to)"]
                if self.estimates_rel is not None else [])
        return head + "\n" + "\n".join(self.differences + tail)


def numbers_apart(a, b) -> float | None:
    """Largest relative difference between the numbers of two JSON-like values (dicts,
    lists, numbers, strings, None) that are otherwise equal; None when they differ otherwise."""
    if isinstance(a, dict) and isinstance(b, dict):
        parts = [numbers_apart(a[k], b[k]) for k in a] if a.keys() == b.keys() else [None]
    elif isinstance(a, list) and isinstance(b, list):
        parts = [numbers_apart(x, y) for x, y in zip(a, b)] if len(a) == len(b) else [None]
    elif _is_number(a) and _is_number(b):
        return 0.0 if a == b else abs(a - b) / max(abs(a), abs(b))
    else:
        return 0.0 if type(a) is type(b) and a == b else None
    return None if None in parts else max(parts, default=0.0)


def _is_number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def compare_verdicts(recorded: dict[tuple[int, str], WheelVerdict], replayed: dict[tuple[int, str], WheelVerdict]
                     ) -> tuple[list[str], float | None]:
    """A line per difference between the recorded and the replayed verdicts, and the largest
    relative difference of their numbers when every difference is only in numbers within
    ``ESTIMATES_REL`` (else None)."""
    differences, apart = [], []  # apart: per difference, numbers_apart (None: not only numbers)
    for key in sorted(set(recorded) | set(replayed)):
        a, b = recorded.get(key), replayed.get(key)
        where = f"axle {key[0]} {key[1]}"
        if a is None or b is None:
            differences.append(f"{where}: not in the recording, replay says {b.alarm}" if a is None else
                               f"{where}: recorded {a.alarm}, replay found no such wheel")
            apart.append(None)
            continue
        for name in _COMPARED:
            va, vb = getattr(a, name), getattr(b, name)
            if va != vb:
                fmt = (lambda v: v.model_dump_json()) if hasattr(va, "model_dump_json") else repr
                differences.append(f"{where}: {name} recorded {fmt(va)} -> replayed {fmt(vb)}")
                apart.append(numbers_apart(*(v.model_dump(mode="json") if hasattr(v, "model_dump") else v
                                             for v in (va, vb))))
    same = apart and None not in apart and max(apart) <= ESTIMATES_REL
    return differences, max(apart) if same else None


MERGE_S = 1.0


def _raw_blocks(path: Path, groups: list[str], start_ns: int | None, end_ns: int | None):
    """Recorded batches, merged per group into blocks of up to ``MERGE_S`` wherever they
    continue each other exactly (next sample index, nominal time): the segmenter gives the
    same events for any blocking, and long blocks replay many times faster."""
    pending: dict[str, list[frames.FrameBatch]] = {}
    counts: dict[str, int] = {}

    def flush(group: str):
        parts = pending.pop(group)
        counts.pop(group)
        first = parts[0]
        stored = [b.wavelengths_nm for b in parts]
        # Joined as stored and converted once: a mix of forms is converted batch by batch.
        if len({a.dtype for a in stored}) > 1:
            stored = [frames.to_nm(a) for a in stored]
        values = frames.to_nm(np.concatenate(stored) if len(stored) > 1 else stored[0])
        return group, first.first_sample_index, first.t0_ns / 1e9, values

    # File order is each group's time order (the recorder writes batches as they come).
    for m in read_messages(path, topics=[rec.raw_topic(g) for g in groups], start_ns=start_ns, end_ns=end_ns,
                           log_time_order=False):
        for batch in frames.decode_all(m.data, convert=False):
            parts = pending.get(batch.group)
            if parts:
                head, n = parts[0], counts[batch.group]
                continues = (batch.first_sample_index == head.first_sample_index + n and
                             batch.t0_ns == head.t0_ns + round(n * 1e9 / head.rate_hz))
                if not continues or n >= MERGE_S * head.rate_hz:
                    yield flush(batch.group)
            pending.setdefault(batch.group, []).append(batch)
            counts[batch.group] = counts.get(batch.group, 0) + batch.frame_count
    for group in list(pending):
        yield flush(group)


def replay_file(path: Path, config_path: Path | None = None, start_s: float | None = None,
                end_s: float | None = None) -> ReplayDiff:
    meta = read_metadata(path)
    notes = []
    try:
        layout = parse_layout(meta[rec.META_LAYOUT]["layout"], f"{path} (recorded layout)")
    except KeyError:
        raise RecordingError(f"{path}: no recorded layout (metadata {rec.META_LAYOUT!r} missing)") from None
    except LayoutError as err:
        raise RecordingError(f"{path}: recorded layout unreadable: {err}") from None
    topics = recorded_topics(path)
    for g in layout.groups:
        if rec.raw_topic(g.name) not in topics:
            raise RecordingError(f"{path}: no channel {rec.raw_topic(g.name)} (raw frames of the layout's "
                                 f"{g.name!r} group): nothing to replay it from")
    recorded_meta = meta.get(rec.META_CONFIG, {})
    train = recorded_meta.get("train") or None
    if "config" in recorded_meta:
        try:
            config = DetectorConfig.model_validate(recorded_meta["config"])
        except ValueError as err:
            raise RecordingError(f"{path}: recorded configuration unreadable by this software: {err}") from None
    else:
        config = DetectorConfig()
        notes.append("no detector configuration in the file (imported?): replayed under the current defaults")
    if config_path is not None:
        try:
            config = DetectorConfig.model_validate(json.loads(Path(config_path).read_text()))
        except (OSError, ValueError) as err:
            raise RecordingError(f"{config_path}: not a detector configuration: {err}") from None
    recorded_state = meta.get(rec.META_SITE_STATE, {}).get("state")
    try:
        site_state = SiteState.from_json(recorded_state) if recorded_state else None
    except (ValueError, KeyError, TypeError) as err:
        raise RecordingError(f"{path}: recorded site state unreadable by this software: {err}") from None
    if rec.META_SITE_STATE not in meta:
        notes.append("no learned site state in the file (older recording?): replayed from scratch")
    start_ns = int(start_s * 1e9) if start_s is not None else None
    end_ns = int(end_s * 1e9) if end_s is not None else None
    recorded, starts, records = {}, [], []
    # one pass over the file's index for the verdicts and the live segmenter's start and record
    for m in read_messages(path, topics=[rec.TOPIC_VERDICT, rec.TOPIC_PASSAGE_START, rec.TOPIC_PASSAGE]):
        if m.topic == rec.TOPIC_VERDICT:
            v = WheelVerdict.model_validate_json(m.data)
            recorded[(v.axle_index, v.side)] = v
        elif m.topic == rec.TOPIC_PASSAGE_START:
            starts.append(PassageStarted.model_validate_json(m.data))
        else:
            records.append(PassageRecord.model_validate_json(m.data))
    live_clock = records[0].clock if records else None
    if live_clock is None:
        notes.append("no live segmenter clock in the file (older recording?): times may differ from the live "
                     "run in the last digits")
    result = run_pipeline(layout, _raw_blocks(path, [g.name for g in layout.groups], start_ns, end_ns),
                          config, SOFTWARE_VERSION, train=train, site_state=site_state, live_clock=live_clock,
                          live_segmenter_train=starts[0].train if starts else None)
    replayed = {(v.axle_index, v.side): v for v in result.verdicts}
    differences, estimates_rel = compare_verdicts(recorded, replayed)
    return ReplayDiff(Path(path), recorded, replayed, differences, notes, estimates_rel)
