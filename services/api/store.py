"""SQLite store (WAL) of passages, verdicts, alarms, wheel histories and recordings.

Every write is one transaction; with WAL a committed transaction survives ``kill -9`` of
the API (``synchronous=NORMAL`` only risks the last transactions on power loss, not on a
process crash).  Migrations are numbered and only ever appended.

Each write that a control room should see at once (a new passage, a new alarm, an
acknowledgement) also appends a row to ``events`` in the same transaction: the event
stream (``GET /events``) is the ordered, resumable log of those rows.  Event ids are
``<store epoch>:<row id>``: a rebuilt store gets a new epoch, so a client resuming with an
id from an older store is recognised instead of silently skipping events.

Detectors publish a wheel's verdict twice: early (flat part final, ``polygon.status ==
"pending"``) and final at passage end; alarms likewise, the final one possibly of a higher
tier.  Both are upserts: a final verdict replaces a pending one, never the reverse; an
alarm keeps its acknowledgement and the highest tier it has had.

Acknowledgements and configuration changes, which no recording holds, are also appended
to a journal beside the database (``<store file>.journal.jsonl``, see
:mod:`services.api.journal`) before they are committed; a rebuilt store replays it.
"""

from __future__ import annotations

import json
import logging
import sqlite3
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from pipeline.alarm_policy import AlarmPolicy, damage_score, escalate
from schemas.messages import ALARM_TIERS, Alarm, ConfigChange, PassageRecord, WheelVerdict
from services.api.identity import wheel_identity
from services.api.journal import Journal
from services.api.models import RecordingIndex

SCHEMA_VERSION = 4
logger = logging.getLogger(__name__)

_MIGRATIONS = {
    1: """
    CREATE TABLE passages (
        passage_id TEXT PRIMARY KEY, site TEXT NOT NULL, t_start_s REAL NOT NULL, t_end_s REAL NOT NULL,
        direction TEXT NOT NULL, axle_count INTEGER NOT NULL, train_id TEXT, record TEXT NOT NULL);
    CREATE INDEX passages_time ON passages (t_start_s);
    CREATE TABLE verdicts (
        passage_id TEXT NOT NULL, axle_index INTEGER NOT NULL, side TEXT NOT NULL, site TEXT NOT NULL,
        t_s REAL NOT NULL, alarm TEXT NOT NULL, verdict TEXT NOT NULL,
        PRIMARY KEY (passage_id, axle_index, side));
    CREATE TABLE alarms (
        alarm_id TEXT PRIMARY KEY, passage_id TEXT NOT NULL, site TEXT NOT NULL, axle_index INTEGER NOT NULL,
        side TEXT NOT NULL, tier TEXT NOT NULL, tier_rank INTEGER NOT NULL, t_s REAL NOT NULL,
        reason TEXT NOT NULL, state TEXT NOT NULL DEFAULT 'open', acked_by TEXT, ack_comment TEXT);
    CREATE INDEX alarms_time ON alarms (t_s);
    CREATE TABLE recordings (
        passage_id TEXT PRIMARY KEY, site TEXT NOT NULL, path TEXT NOT NULL, t_start_s REAL NOT NULL,
        t_end_s REAL NOT NULL, axle_count INTEGER NOT NULL, alarms INTEGER NOT NULL, train_id TEXT);
    """,
    # Escalation, vehicle identity and acknowledgement time on alarms; wheel histories;
    # the event log behind GET /events; which config version decided which passage.
    2: """
    ALTER TABLE alarms ADD COLUMN detector_tier TEXT;
    ALTER TABLE alarms ADD COLUMN escalation TEXT;
    ALTER TABLE alarms ADD COLUMN vehicle TEXT;
    ALTER TABLE alarms ADD COLUMN axle_in_vehicle INTEGER;
    ALTER TABLE alarms ADD COLUMN acked_at_s REAL;
    CREATE INDEX alarms_rank ON alarms (tier_rank, t_s);
    CREATE INDEX alarms_vehicle ON alarms (vehicle, t_s);
    CREATE INDEX alarms_site ON alarms (site, t_s);
    CREATE TABLE wheel_history (
        vehicle TEXT NOT NULL, axle_in_vehicle INTEGER NOT NULL, side TEXT NOT NULL,
        passage_id TEXT NOT NULL, site TEXT NOT NULL, axle_index INTEGER NOT NULL, t_s REAL NOT NULL,
        detector_tier TEXT NOT NULL, damage_score REAL NOT NULL, flat_depth_mm REAL,
        polygon_level_db REAL, speed_kmh REAL NOT NULL, config_version TEXT NOT NULL,
        PRIMARY KEY (vehicle, axle_in_vehicle, side, passage_id));
    CREATE INDEX wheel_history_time ON wheel_history (vehicle, axle_in_vehicle, side, t_s);
    CREATE TABLE events (
        seq INTEGER PRIMARY KEY AUTOINCREMENT, kind TEXT NOT NULL, data TEXT NOT NULL);
    CREATE TABLE config_versions (
        config_version TEXT NOT NULL, passage_id TEXT NOT NULL, site TEXT NOT NULL, t_s REAL NOT NULL,
        PRIMARY KEY (config_version, passage_id));
    CREATE TABLE store_meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
    """,
    # Indexes in the exact order of the alarm listings (tie broken by id), so a page is read
    # off the index without a sort.
    3: """
    DROP INDEX alarms_time;
    DROP INDEX alarms_rank;
    DROP INDEX alarms_vehicle;
    DROP INDEX alarms_site;
    CREATE INDEX alarms_newest ON alarms (t_s DESC, alarm_id);
    CREATE INDEX alarms_worst ON alarms (tier_rank DESC, t_s DESC, alarm_id);
    CREATE INDEX alarms_site_newest ON alarms (site, t_s DESC, alarm_id);
    CREATE INDEX alarms_vehicle_newest ON alarms (vehicle, t_s DESC, alarm_id);
    CREATE INDEX alarms_tier_newest ON alarms (tier, t_s DESC, alarm_id);
    """,
    # Detector configuration changes made through the API (who, when, why), per site.
    4: """
    CREATE TABLE config_changes (
        seq INTEGER PRIMARY KEY AUTOINCREMENT, site TEXT NOT NULL, version TEXT NOT NULL,
        config TEXT NOT NULL, changed_by TEXT NOT NULL, comment TEXT NOT NULL, t_s REAL NOT NULL,
        UNIQUE (site, version, t_s));
    CREATE INDEX config_changes_site ON config_changes (site, seq);
    """,
}

_ALARM_COLUMNS = ("alarm_id, passage_id, site, axle_index, side, tier, COALESCE(detector_tier, tier) "
                  "AS detector_tier, escalation, t_s, reason, state, acked_by, ack_comment, acked_at_s, "
                  "vehicle, axle_in_vehicle")


class StoreCorrupt(Exception):
    """The database file is not a usable SQLite store."""


@dataclass(frozen=True)
class Event:
    """One entry of the event log: ``kind`` is ``passage``, ``alarm`` (new), ``escalation``
    (an alarm's tier went up) or ``ack``."""

    id: str
    kind: str
    data: dict


def _rank(tier: str) -> int:
    return ALARM_TIERS.index(tier)


def _first_seen_s(version: dict) -> float:
    """When a configuration version first appeared: its first change or first decided passage."""
    return min(t for t in [version["first_t_s"], *(ch["t_s"] for ch in version["changes"])] if t is not None)


def _max_dp(defects) -> float | None:
    depths = [d.depth_mm for d in defects if d.depth_mm is not None]
    return max(depths) if depths else None


class Store:
    """The API's database; safe to share between threads (one connection per thread).

    Parameters
    ----------
    path : SQLite file, created with its parent directory when missing.
    policy : gives the repeat-offender rule and the damage-score weights applied on ingest.
    """

    def __init__(self, path: Path, policy: AlarmPolicy | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.policy = policy or AlarmPolicy()
        self.journal = Journal(self.path.with_name(self.path.name + ".journal.jsonl"))
        self._local = threading.local()
        # Alarm counts per filter, valid while no alarm changed: a control room re-reads the
        # same few filters many times a second, and counting is the costly part of a page.
        self._alarm_writes = 0
        self._counts: dict[tuple, tuple[int, int]] = {}
        self._counts_lock = threading.Lock()
        try:
            self._migrate()
            self.epoch = self._epoch()
        except sqlite3.DatabaseError as err:
            raise StoreCorrupt(f"{self.path}: {err}") from None

    def conn(self) -> sqlite3.Connection:
        c = getattr(self._local, "conn", None)
        if c is None:
            c = sqlite3.connect(self.path, timeout=10)
            c.row_factory = sqlite3.Row
            c.execute("PRAGMA journal_mode=WAL")
            c.execute("PRAGMA synchronous=NORMAL")
            self._local.conn = c
        return c

    def _migrate(self) -> None:
        c = self.conn()
        if c.execute("PRAGMA quick_check").fetchone()[0] != "ok":
            raise sqlite3.DatabaseError("integrity check failed")
        version = c.execute("PRAGMA user_version").fetchone()[0]
        if version > SCHEMA_VERSION:
            raise sqlite3.DatabaseError(f"store schema {version} is newer than this software ({SCHEMA_VERSION})")
        for v in sorted(_MIGRATIONS):
            if v > version:
                # executescript commits on its own: BEGIN/COMMIT make the migration atomic.
                c.executescript(f"BEGIN; {_MIGRATIONS[v]}; PRAGMA user_version = {v}; COMMIT;")

    def _epoch(self) -> str:
        with self.conn() as c:
            c.execute("INSERT OR IGNORE INTO store_meta VALUES ('epoch', ?)", (uuid.uuid4().hex[:8],))
            return c.execute("SELECT value FROM store_meta WHERE key = 'epoch'").fetchone()[0]

    def writable(self) -> bool:
        try:
            with self.conn() as c:
                c.execute("INSERT OR REPLACE INTO store_meta VALUES ('probe', ?)", (str(time.time()),))
            return True
        except sqlite3.Error:
            return False

    def _alarms_changed(self) -> None:
        with self._counts_lock:
            self._alarm_writes += 1
            self._counts.clear()

    # -- events ------------------------------------------------------------------------------
    def _event(self, c: sqlite3.Connection, kind: str, data: dict) -> Event:
        cur = c.execute("INSERT INTO events (kind, data) VALUES (?, ?)", (kind, json.dumps(data)))
        return Event(f"{self.epoch}:{cur.lastrowid}", kind, data)

    def events_after(self, event_id: str | None, limit: int = 1000, backlog: int = 100) -> list[Event]:
        """Events newer than ``event_id``; for ``None`` or an id of another store epoch, the
        last ``backlog`` events (a client that cannot be resumed exactly sees recent history)."""
        epoch, _, seq = (event_id or "").partition(":")
        if epoch == self.epoch and seq.isdigit():
            rows = self.conn().execute("SELECT * FROM events WHERE seq > ? ORDER BY seq LIMIT ?",
                                       (int(seq), limit)).fetchall()
        else:
            rows = self.conn().execute("SELECT * FROM (SELECT * FROM events ORDER BY seq DESC LIMIT ?) "
                                       "ORDER BY seq", (backlog,)).fetchall()
        return [Event(f"{self.epoch}:{r['seq']}", r["kind"], json.loads(r["data"])) for r in rows]

    def event_seq(self, event: Event) -> int:
        """Position of an event of this store's epoch in the log (-1 for another epoch)."""
        epoch, _, seq = event.id.partition(":")
        return int(seq) if epoch == self.epoch else -1

    # -- writes ------------------------------------------------------------------------------
    def add_passage(self, p: PassageRecord) -> list[Event]:
        """Store a passage record (a repeat replaces it).  A record without ``train_id`` (the
        segmenter's) does not erase the one a detector worker matched from the train describer."""
        with self.conn() as c:
            known = c.execute("SELECT train_id FROM passages WHERE passage_id = ?", (p.passage_id,)).fetchone()
            if known is not None and p.train_id is None and known["train_id"] is not None:
                p = p.model_copy(update={"train_id": known["train_id"]})
            c.execute("INSERT OR REPLACE INTO passages VALUES (?,?,?,?,?,?,?,?)",
                      (p.passage_id, p.site, p.t_start_s, p.t_end_s, p.direction, p.axle_count,
                       p.train_id, p.model_dump_json(by_alias=True)))
            for row in c.execute("SELECT verdict FROM verdicts WHERE passage_id = ?", (p.passage_id,)).fetchall():
                self._link_wheel(c, p, WheelVerdict.model_validate_json(row["verdict"]))
            events = [] if known else [self._event(c, "passage", {
                "passage_id": p.passage_id, "site": p.site, "t_start_s": p.t_start_s, "t_end_s": p.t_end_s,
                "axle_count": p.axle_count, "train_id": p.train_id, "direction": p.direction})]
            # Early alarms came before the passage told whose wheels they are: escalate them now.
            for row in c.execute(f"SELECT {_ALARM_COLUMNS} FROM alarms WHERE passage_id = ?",
                                 (p.passage_id,)).fetchall():
                event = self._upsert_alarm(c, Alarm(
                    alarm_id=row["alarm_id"], passage_id=row["passage_id"], site=row["site"],
                    axle_index=row["axle_index"], side=row["side"], tier=row["detector_tier"],
                    t_s=row["t_s"], reason=row["reason"]))
                events += [event] if event else []
        self._alarms_changed()  # wheel identities may have been filled in
        return events

    def add_verdict(self, v: WheelVerdict) -> list[Event]:
        """Store a wheel's verdict; a pending one (early, polygon to follow) never replaces a final one."""
        with self.conn() as c:
            if v.polygon.status == "pending":
                old = c.execute("SELECT json_extract(verdict, '$.polygon.status') AS polygon FROM verdicts "
                                "WHERE passage_id = ? AND axle_index = ? AND side = ?",
                                (v.passage_id, v.axle_index, v.side)).fetchone()
                if old is not None and old["polygon"] != "pending":
                    return []
            c.execute("INSERT OR REPLACE INTO verdicts VALUES (?,?,?,?,?,?,?)",
                      (v.passage_id, v.axle_index, v.side, v.site, v.t_s, v.alarm,
                       v.model_dump_json(by_alias=True)))
            c.execute("INSERT OR IGNORE INTO config_versions VALUES (?,?,?,?)",
                      (v.config_version, v.passage_id, v.site, v.t_s))
            passage = self._passage(c, v.passage_id)
            if passage is not None:
                self._link_wheel(c, passage, v)
        self._alarms_changed()
        return []

    def _link_wheel(self, c: sqlite3.Connection, p: PassageRecord, v: WheelVerdict) -> None:
        """Wheel history row of a verdict whose passage is known (damage score from the row before)."""
        ident = wheel_identity(p, v.axle_index)
        if ident is None:
            return
        vehicle, axle_in_vehicle = ident
        before = c.execute("SELECT damage_score FROM wheel_history WHERE vehicle = ? AND axle_in_vehicle = ? "
                           "AND side = ? AND t_s < ? ORDER BY t_s DESC LIMIT 1",
                           (vehicle, axle_in_vehicle, v.side, v.t_s)).fetchone()
        score = damage_score(before["damage_score"] if before else 0.0, v.alarm, self.policy)
        c.execute("INSERT OR REPLACE INTO wheel_history VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)",
                  (vehicle, axle_in_vehicle, v.side, v.passage_id, v.site, v.axle_index, v.t_s, v.alarm,
                   score, _max_dp(v.flat.defects), v.polygon.level_db, v.speed_kmh, v.config_version))
        c.execute("UPDATE alarms SET vehicle = ?, axle_in_vehicle = ? WHERE passage_id = ? AND axle_index = ? "
                  "AND side = ?", (vehicle, axle_in_vehicle, v.passage_id, v.axle_index, v.side))

    def add_alarm(self, a: Alarm) -> list[Event]:
        """Store an alarm, raised by repeat-offender escalation when the wheel's history says so.

        An alarm id seen before (the early alarm, then the final one at passage end) is
        updated: acknowledgement kept, tiers never lowered, an ``escalation`` event when the
        tier went up, nothing for an identical repeat."""
        with self.conn() as c:
            event = self._upsert_alarm(c, a)
        self._alarms_changed()
        return [event] if event else []

    def _upsert_alarm(self, c: sqlite3.Connection, a: Alarm) -> Event | None:
        old = c.execute(f"SELECT {_ALARM_COLUMNS} FROM alarms WHERE alarm_id = ?", (a.alarm_id,)).fetchone()
        if old is not None and _rank(a.tier) < _rank(old["detector_tier"]):
            a = a.model_copy(update={"tier": old["detector_tier"], "reason": old["reason"]})
        tier, escalation, vehicle, axle_in_vehicle = self._escalated(c, a)
        if old is None:
            c.execute("INSERT INTO alarms (alarm_id, passage_id, site, axle_index, side, tier, tier_rank, t_s, "
                      "reason, detector_tier, escalation, vehicle, axle_in_vehicle) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)",
                      (a.alarm_id, a.passage_id, a.site, a.axle_index, a.side, tier, _rank(tier),
                       a.t_s, a.reason, a.tier, escalation, vehicle, axle_in_vehicle))
            return self._event(c, "alarm", self._alarm_row(c, a.alarm_id))
        if _rank(tier) <= _rank(old["tier"]):
            tier, escalation = old["tier"], old["escalation"]
        vehicle, axle_in_vehicle = vehicle or old["vehicle"], axle_in_vehicle or old["axle_in_vehicle"]
        if (tier, escalation, a.tier, a.reason, vehicle, axle_in_vehicle) == (
                old["tier"], old["escalation"], old["detector_tier"], old["reason"], old["vehicle"],
                old["axle_in_vehicle"]):
            return None
        c.execute("UPDATE alarms SET tier = ?, tier_rank = ?, reason = ?, detector_tier = ?, escalation = ?, "
                  "vehicle = ?, axle_in_vehicle = ? WHERE alarm_id = ?",
                  (tier, _rank(tier), a.reason, a.tier, escalation, vehicle, axle_in_vehicle, a.alarm_id))
        if _rank(tier) > _rank(old["tier"]):
            return self._event(c, "escalation", self._alarm_row(c, a.alarm_id))
        return None

    def _escalated(self, c: sqlite3.Connection, a: Alarm) -> tuple[str, str | None, str | None, int | None]:
        """``(tier, escalation, vehicle, axle_in_vehicle)`` of an alarm after repeat-offender
        escalation, when its wheel's identity and history are known."""
        tier, escalation, vehicle, axle_in_vehicle = a.tier, None, None, None
        wheel = c.execute("SELECT vehicle, axle_in_vehicle FROM wheel_history WHERE passage_id = ? "
                          "AND axle_index = ? AND side = ?", (a.passage_id, a.axle_index, a.side)).fetchone()
        if wheel is not None:
            vehicle, axle_in_vehicle = wheel["vehicle"], wheel["axle_in_vehicle"]
            earlier = c.execute("SELECT detector_tier FROM wheel_history WHERE vehicle = ? AND "
                                "axle_in_vehicle = ? AND side = ? AND t_s < ? ORDER BY t_s DESC LIMIT ?",
                                (vehicle, axle_in_vehicle, a.side, a.t_s,
                                 self.policy.repeat_offender.passages)).fetchall()
            tier, escalation = escalate(a.tier, [r["detector_tier"] for r in earlier], self.policy)
        return tier, escalation, vehicle, axle_in_vehicle

    def add_recording(self, r: RecordingIndex) -> list[Event]:
        """Index a recording.  Its ``train_id`` (the worker's match from the train describer)
        names the passage's wheels when the passage record came without one."""
        with self.conn() as c:
            c.execute("INSERT OR REPLACE INTO recordings VALUES (?,?,?,?,?,?,?,?)",
                      (r.passage_id, r.site, r.path, r.t_start_s, r.t_end_s, r.axle_count, r.alarms, r.train_id))
            passage = self._passage(c, r.passage_id)
        if r.train_id is not None and passage is not None and passage.train_id is None:
            return self.add_passage(passage.model_copy(update={"train_id": r.train_id}))
        return []

    def acknowledge(self, alarm_id: str, operator: str, comment: str, at_s: float) -> tuple[dict, list[Event]] | None:
        """Mark an alarm acknowledged; ``None`` when there is no such alarm.  Acknowledging
        again replaces operator and comment (the event log and the journal keep every one)."""
        if self.alarm(alarm_id) is None:
            return None
        self.journal.append({"kind": "ack", "alarm_id": alarm_id, "operator": operator, "comment": comment,
                             "t_s": at_s})
        return self._apply_ack(alarm_id, operator, comment, at_s)

    def _apply_ack(self, alarm_id: str, operator: str, comment: str, at_s: float) -> tuple[dict, list[Event]] | None:
        with self.conn() as c:
            cur = c.execute("UPDATE alarms SET state = 'acknowledged', acked_by = ?, ack_comment = ?, "
                            "acked_at_s = ? WHERE alarm_id = ?", (operator, comment, at_s, alarm_id))
            if cur.rowcount == 0:
                return None
            row = self._alarm_row(c, alarm_id)
            event = self._event(c, "ack", row)
        self._alarms_changed()
        return row, [event]

    def add_config_change(self, change: ConfigChange) -> None:
        """Record a detector configuration change (journal first, then the store)."""
        self.journal.append({"kind": "config", "change": change.model_dump(mode="json", by_alias=True)})
        self._insert_config_change(change)

    def _insert_config_change(self, change: ConfigChange) -> None:
        with self.conn() as c:
            c.execute("INSERT OR IGNORE INTO config_changes (site, version, config, changed_by, comment, t_s) "
                      "VALUES (?,?,?,?,?,?)", (change.site, change.version, json.dumps(change.config),
                                               change.changed_by, change.comment, change.t_s))

    def replay_journal(self) -> tuple[int, int, int]:
        """Apply the journal's acknowledgements and configuration changes (a rebuilt store);
        returns ``(acks applied, acks of alarms not in the store, config changes)``."""
        applied = missing = configs = 0
        for entry in self.journal.entries():
            try:
                if entry.get("kind") == "ack":
                    done = self._apply_ack(str(entry["alarm_id"]), str(entry["operator"]),
                                           str(entry.get("comment", "")), float(entry["t_s"]))
                    applied, missing = (applied + 1, missing) if done else (applied, missing + 1)
                elif entry.get("kind") == "config":
                    self._insert_config_change(ConfigChange.model_validate(entry["change"]))
                    configs += 1
            except (KeyError, TypeError, ValueError) as err:  # pydantic's ValidationError is a ValueError
                logger.warning("journal entry %s is not usable (%s): skipped", entry, err)
        return applied, missing, configs

    # -- reads -------------------------------------------------------------------------------
    @staticmethod
    def _alarm_row(c: sqlite3.Connection, alarm_id: str) -> dict | None:
        row = c.execute(f"SELECT {_ALARM_COLUMNS} FROM alarms WHERE alarm_id = ?", (alarm_id,)).fetchone()
        return dict(row) if row else None

    def alarm(self, alarm_id: str) -> dict | None:
        return self._alarm_row(self.conn(), alarm_id)

    def alarms(self, *, site=None, tier=None, state=None, since=None, until=None, vehicle=None,
               sort="newest", limit=100, offset=0) -> tuple[list[dict], int]:
        """One page of alarms and the number of alarms matching the filters."""
        where, args = [], []
        for col, val in (("site", site), ("tier", tier), ("state", state), ("vehicle", vehicle)):
            if val is not None:
                where.append(f"{col} = ?")
                args.append(val)
        if since is not None:
            where.append("t_s >= ?")
            args.append(since)
        if until is not None:
            where.append("t_s < ?")
            args.append(until)
        clause = f"WHERE {' AND '.join(where)}" if where else ""
        order = "tier_rank DESC, t_s DESC, alarm_id" if sort == "worst" else "t_s DESC, alarm_id"
        c = self.conn()
        rows = c.execute(f"SELECT {_ALARM_COLUMNS} FROM alarms {clause} ORDER BY {order} LIMIT ? OFFSET ?",
                         (*args, limit, offset)).fetchall()
        return [dict(r) for r in rows], self._alarm_count(c, clause, tuple(args))

    def _alarm_count(self, c: sqlite3.Connection, clause: str, args: tuple) -> int:
        with self._counts_lock:
            writes = self._alarm_writes
            cached = self._counts.get((clause, args))
        if cached is not None and cached[0] == writes:
            return cached[1]
        total = c.execute(f"SELECT COUNT(*) FROM alarms {clause}", args).fetchone()[0]
        with self._counts_lock:
            if len(self._counts) > 1000:
                self._counts.clear()
            self._counts[(clause, args)] = (writes, total)
        return total

    def passages(self, *, site=None, limit=100, offset=0) -> tuple[list[dict], int]:
        clause, args = ("WHERE site = ?", (site,)) if site is not None else ("", ())
        c = self.conn()
        rows = c.execute(f"SELECT record FROM passages {clause} ORDER BY t_start_s DESC LIMIT ? OFFSET ?",
                         (*args, limit, offset)).fetchall()
        total = c.execute(f"SELECT COUNT(*) FROM passages {clause}", args).fetchone()[0]
        return [json.loads(r["record"]) for r in rows], total

    @staticmethod
    def _passage(c: sqlite3.Connection, passage_id: str) -> PassageRecord | None:
        row = c.execute("SELECT record FROM passages WHERE passage_id = ?", (passage_id,)).fetchone()
        return PassageRecord.model_validate_json(row["record"]) if row else None

    def passage(self, passage_id: str) -> PassageRecord | None:
        return self._passage(self.conn(), passage_id)

    def verdicts(self, passage_id: str) -> list[WheelVerdict]:
        rows = self.conn().execute("SELECT verdict FROM verdicts WHERE passage_id = ? "
                                   "ORDER BY axle_index, side", (passage_id,)).fetchall()
        return [WheelVerdict.model_validate_json(r["verdict"]) for r in rows]

    def passage_alarms(self, passage_id: str) -> dict[tuple[int, str], dict]:
        rows = self.conn().execute(f"SELECT {_ALARM_COLUMNS} FROM alarms WHERE passage_id = ?",
                                   (passage_id,)).fetchall()
        return {(r["axle_index"], r["side"]): dict(r) for r in rows}

    def wheel_identities(self, passage_id: str) -> dict[tuple[int, str], tuple[str, int, float]]:
        """``(axle_index, side) -> (vehicle, axle_in_vehicle, damage_score)`` of a passage's known wheels."""
        rows = self.conn().execute("SELECT axle_index, side, vehicle, axle_in_vehicle, damage_score "
                                   "FROM wheel_history WHERE passage_id = ?", (passage_id,)).fetchall()
        return {(r["axle_index"], r["side"]): (r["vehicle"], r["axle_in_vehicle"], r["damage_score"]) for r in rows}

    def wheel_history(self, vehicle: str, axle_in_vehicle: int, side: str, limit: int = 1000) -> list[dict]:
        """A wheel's verdict summaries, oldest first, with the tier after escalation where it alarmed."""
        rows = self.conn().execute(
            "SELECT h.passage_id, h.site, h.axle_index, h.t_s, h.detector_tier, "
            "COALESCE(a.tier, h.detector_tier) AS tier, a.escalation, h.damage_score, h.flat_depth_mm, "
            "h.polygon_level_db, h.speed_kmh, h.config_version FROM wheel_history h "
            "LEFT JOIN alarms a ON a.alarm_id = h.passage_id || '/' || h.axle_index || '/' || h.side "
            "WHERE h.vehicle = ? AND h.axle_in_vehicle = ? AND h.side = ? ORDER BY h.t_s DESC LIMIT ?",
            (vehicle, axle_in_vehicle, side, limit)).fetchall()
        return [dict(r) for r in reversed(rows)]

    def recordings(self, *, site=None, limit=100, offset=0) -> tuple[list[dict], int]:
        clause, args = ("WHERE r.site = ?", (site,)) if site is not None else ("", ())
        c = self.conn()
        rows = c.execute(
            "SELECT r.*, (SELECT group_concat(config_version) FROM config_versions cv "
            f"WHERE cv.passage_id = r.passage_id) AS config_versions FROM recordings r {clause} "
            "ORDER BY r.t_start_s DESC LIMIT ? OFFSET ?", (*args, limit, offset)).fetchall()
        total = c.execute(f"SELECT COUNT(*) FROM recordings r {clause}", args).fetchone()[0]
        out = []
        for r in rows:
            d = dict(r)
            d["config_versions"] = sorted(d["config_versions"].split(",")) if d["config_versions"] else []
            out.append(d)
        return out, total

    def recordings_for_retention(self) -> list[dict]:
        """Every indexed recording with its count of alarms still open."""
        rows = self.conn().execute(
            "SELECT r.passage_id, r.path, r.t_end_s, (SELECT COUNT(*) FROM alarms a WHERE "
            "a.passage_id = r.passage_id AND a.state = 'open') AS open_alarms FROM recordings r").fetchall()
        return [dict(r) for r in rows]

    def forget_recording(self, passage_id: str) -> None:
        """The file is gone (retention): drop it from the index; passage and verdicts stay."""
        with self.conn() as c:
            c.execute("DELETE FROM recordings WHERE passage_id = ?", (passage_id,))

    def recording(self, passage_id: str) -> dict | None:
        row = self.conn().execute("SELECT * FROM recordings WHERE passage_id = ?", (passage_id,)).fetchone()
        return dict(row) if row else None

    def config_changes(self, site: str | None = None) -> list[dict]:
        """Configuration changes made through the API, oldest first (``config`` parsed)."""
        clause, args = ("WHERE site = ?", (site,)) if site is not None else ("", ())
        rows = self.conn().execute(f"SELECT site, version, config, changed_by, comment, t_s FROM config_changes "
                                   f"{clause} ORDER BY seq", args).fetchall()
        return [{**dict(r), "config": json.loads(r["config"])} for r in rows]

    def latest_config_changes(self) -> list[ConfigChange]:
        """Each site's configuration in force: its latest change."""
        rows = self.conn().execute(
            "SELECT site, version, config, changed_by, comment, t_s FROM config_changes WHERE seq IN "
            "(SELECT MAX(seq) FROM config_changes GROUP BY site) ORDER BY site").fetchall()
        return [ConfigChange(site=r["site"], version=r["version"], config=json.loads(r["config"]),
                             changed_by=r["changed_by"], comment=r["comment"], t_s=r["t_s"]) for r in rows]

    def config_versions(self) -> list[dict]:
        """Every detector configuration version, from a change made through the API or seen in
        verdicts: its changes (who, when, why), the passages and recordings it decided."""
        c = self.conn()
        decided = {r["config_version"]: dict(r) for r in c.execute(
            "SELECT config_version, COUNT(*) AS passages, MIN(t_s) AS first_t_s, MAX(t_s) AS last_t_s, "
            "(SELECT COUNT(*) FROM recordings r WHERE r.passage_id IN (SELECT passage_id FROM config_versions "
            "cv2 WHERE cv2.config_version = cv.config_version)) AS recordings "
            "FROM config_versions cv GROUP BY config_version").fetchall()}
        changes: dict[str, list[dict]] = {}
        for ch in self.config_changes():
            changes.setdefault(ch["version"], []).append(
                {k: ch[k] for k in ("site", "changed_by", "comment", "t_s")})
        out = []
        for version in set(decided) | set(changes):
            d = decided.get(version, {"passages": 0, "recordings": 0, "first_t_s": None, "last_t_s": None})
            ends = c.execute(
                "SELECT (SELECT passage_id FROM config_versions WHERE config_version = ?1 ORDER BY t_s LIMIT 1), "
                "(SELECT passage_id FROM config_versions WHERE config_version = ?1 ORDER BY t_s DESC LIMIT 1)",
                (version,)).fetchone()
            out.append({"config_version": version, "passages": d["passages"], "recordings": d["recordings"],
                        "first_t_s": d["first_t_s"], "last_t_s": d["last_t_s"], "first_passage_id": ends[0],
                        "last_passage_id": ends[1], "changes": changes.get(version, [])})
        return sorted(out, key=_first_seen_s)

    def totals(self) -> dict[str, int]:
        c = self.conn()
        return {table: c.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0]
                for table in ("passages", "verdicts", "alarms", "recordings")}

    def open_alarms_by_tier(self) -> dict[str, int]:
        rows = self.conn().execute("SELECT tier, COUNT(*) AS n FROM alarms WHERE state = 'open' GROUP BY tier")
        return {r["tier"]: r["n"] for r in rows}
