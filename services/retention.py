"""Retention of passage recordings: by age and by disk budget, never a file with an open alarm.

The API applies it (it knows which alarms are still open); deleting a recording removes
the raw data only: the passage, its verdicts and alarms stay in the store.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

logger = logging.getLogger(__name__)


class RetentionPolicy(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    max_age_days: float | None = Field(default=365.0, gt=0, description="older recordings are deleted")
    max_total_gb: float | None = Field(default=100.0, gt=0,
                                       description="oldest recordings are deleted while the total is above this")


@dataclass(frozen=True)
class StoredRecording:
    passage_id: str
    path: Path
    t_end_s: float
    size_bytes: int
    open_alarms: int


def plan_deletions(recordings: list[StoredRecording], policy: RetentionPolicy, now_s: float) -> list[StoredRecording]:
    """Which recordings to delete, oldest first.  A recording with an open alarm is never
    chosen, even when that leaves the budget exceeded (the log says so)."""
    oldest_first = sorted(recordings, key=lambda r: (r.t_end_s, r.passage_id))
    doomed: list[StoredRecording] = []
    if policy.max_age_days is not None:
        cutoff = now_s - policy.max_age_days * 86400
        doomed += [r for r in oldest_first if r.t_end_s < cutoff and r.open_alarms == 0]
    if policy.max_total_gb is not None:
        budget = policy.max_total_gb * 1e9
        total = sum(r.size_bytes for r in oldest_first) - sum(r.size_bytes for r in doomed)
        chosen = {r.passage_id for r in doomed}
        for r in oldest_first:
            if total <= budget:
                break
            if r.passage_id not in chosen and r.open_alarms == 0:
                doomed.append(r)
                chosen.add(r.passage_id)
                total -= r.size_bytes
        if total > budget:
            logger.warning("recordings use %.1f GB, above the %.1f GB budget: the rest hold open alarms",
                           total / 1e9, policy.max_total_gb)
    return sorted(doomed, key=lambda r: (r.t_end_s, r.passage_id))


def apply_deletions(doomed: list[StoredRecording]) -> list[StoredRecording]:
    """Delete the files; returns those actually deleted (a missing file counts as deleted)."""
    done = []
    for r in doomed:
        try:
            r.path.unlink(missing_ok=True)
        except OSError as err:
            logger.warning("cannot delete recording %s: %s", r.path, err)
            continue
        logger.info("retention: deleted %s (%s, %.1f MB)", r.path, r.passage_id, r.size_bytes / 1e6)
        done.append(r)
    return done
