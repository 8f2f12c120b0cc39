"""Rebuilding the store from the MCAP recordings, and opening a store that may be missing or corrupt.

Everything the store holds except the operators' writes is in the recordings (passage,
verdicts, alarms per file), so a lost or corrupt database is rebuilt from
``<data_dir>/recordings/**/*.mcap``; acknowledgements and configuration changes are then
replayed from the store's journal (:mod:`services.api.journal`).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

from pydantic import ValidationError

from pipeline.alarm_policy import AlarmPolicy
from schemas import recording as rec
from schemas.messages import Alarm, PassageRecord, WheelVerdict
from services.api.models import RecordingIndex
from services.api.store import Store, StoreCorrupt
from services.recorder import RecordingError, read_messages

logger = logging.getLogger(__name__)

STORE_NAME = "trackside.sqlite"


@dataclass
class RebuildSummary:
    files: int = 0
    passages: int = 0
    verdicts: int = 0
    alarms: int = 0
    acks: int = 0  # replayed from the journal
    acks_without_alarm: int = 0  # journalled acks of alarms no recording holds any more
    config_changes: int = 0
    skipped: list[str] = field(default_factory=list)  # "<file>: <why>"


def rebuild_from_recordings(data_dir: Path, store: Store | None = None) -> RebuildSummary:
    """Ingest every finished recording under ``data_dir/recordings`` into ``store``
    (default: ``data_dir/trackside.sqlite``), oldest file first.

    Within a file the passage goes in first, then its verdicts, then its alarms, so wheel
    histories, damage scores and repeat-offender escalation come out as they did live.
    Unreadable files and files without a passage record (a detector stopped mid-passage)
    are skipped and named in the summary.  Then the journal's acknowledgements and
    configuration changes are applied.
    """
    data_dir = Path(data_dir)
    store = store or Store(data_dir / STORE_NAME)
    summary = RebuildSummary()
    files = sorted((data_dir / "recordings").rglob("*.mcap"), key=lambda p: p.name)
    for path in files:
        try:
            by_topic: dict[str, list[bytes]] = {rec.TOPIC_PASSAGE: [], rec.TOPIC_VERDICT: [], rec.TOPIC_ALARM: []}
            for m in read_messages(path, topics=list(by_topic)):
                by_topic[m.topic].append(m.data)
            if not by_topic[rec.TOPIC_PASSAGE]:
                summary.skipped.append(f"{path}: no passage record")
                continue
            passage = PassageRecord.model_validate_json(by_topic[rec.TOPIC_PASSAGE][-1])
            verdicts = [WheelVerdict.model_validate_json(d) for d in by_topic[rec.TOPIC_VERDICT]]
            alarms = [Alarm.model_validate_json(d) for d in by_topic[rec.TOPIC_ALARM]]
        except (RecordingError, ValidationError) as err:
            summary.skipped.append(f"{path}: {err}")
            continue
        store.add_passage(passage)
        for v in verdicts:
            store.add_verdict(v)
        for a in alarms:
            store.add_alarm(a)
        store.add_recording(RecordingIndex(passage_id=passage.passage_id, site=passage.site, path=str(path),
                                           t_start_s=passage.t_start_s, t_end_s=passage.t_end_s,
                                           axle_count=passage.axle_count, alarms=len(alarms),
                                           train_id=passage.train_id))
        summary.files += 1
        summary.passages += 1
        summary.verdicts += len(verdicts)
        summary.alarms += len(alarms)
    summary.acks, summary.acks_without_alarm, summary.config_changes = store.replay_journal()
    return summary


def open_store(store_path: Path, data_dir: Path, policy: AlarmPolicy | None = None) -> Store:
    """The store at ``store_path``; rebuilt from the recordings when it is missing, or when
    it is corrupt (the corrupt file is kept beside it as ``<name>.corrupt-<unix time>``)."""
    store_path = Path(store_path)
    existed = store_path.exists()
    try:
        store = Store(store_path, policy)
    except StoreCorrupt as err:
        aside = store_path.with_name(f"{store_path.name}.corrupt-{int(time.time())}")
        logger.error("store %s is corrupt (%s): moved to %s, rebuilding from recordings", store_path, err, aside)
        store_path.replace(aside)
        for suffix in ("-wal", "-shm"):
            Path(str(store_path) + suffix).unlink(missing_ok=True)
        existed = False
        store = Store(store_path, policy)
    if not existed:
        summary = rebuild_from_recordings(data_dir, store)
        if summary.files or summary.skipped or summary.acks or summary.config_changes:
            logger.warning("store rebuilt from %d recordings (%d passages, %d alarms) and the journal (%d acks, "
                           "%d of alarms no longer recorded, %d config changes); skipped: %s",
                           summary.files, summary.passages, summary.alarms, summary.acks,
                           summary.acks_without_alarm, summary.config_changes, summary.skipped or "none")
    return store
