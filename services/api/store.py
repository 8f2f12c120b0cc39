"""SQLite store (WAL) of passages, verdicts, alarms and recordings, fed from Zenoh."""

from __future__ import annotations

import json
import sqlite3
import threading
from pathlib import Path

from schemas.messages import ALARM_TIERS, Alarm, PassageRecord, WheelVerdict

SCHEMA_VERSION = 1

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
}


class Store:
    def __init__(self, path: Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._local = threading.local()
        self._migrate()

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
        version = c.execute("PRAGMA user_version").fetchone()[0]
        for v in sorted(_MIGRATIONS):
            if v > version:
                with c:
                    c.executescript(_MIGRATIONS[v])
                    c.execute(f"PRAGMA user_version = {v}")

    def writable(self) -> bool:
        try:
            with self.conn() as c:
                c.execute("CREATE TABLE IF NOT EXISTS _probe (x)")
            return True
        except sqlite3.Error:
            return False

    # -- writes ------------------------------------------------------------------------------
    def add_passage(self, p: PassageRecord) -> None:
        with self.conn() as c:
            c.execute("INSERT OR REPLACE INTO passages VALUES (?,?,?,?,?,?,?,?)",
                      (p.passage_id, p.site, p.t_start_s, p.t_end_s, p.direction, p.axle_count,
                       p.train_id, p.model_dump_json(by_alias=True)))

    def add_verdict(self, v: WheelVerdict) -> None:
        with self.conn() as c:
            c.execute("INSERT OR REPLACE INTO verdicts VALUES (?,?,?,?,?,?,?)",
                      (v.passage_id, v.axle_index, v.side, v.site, v.t_s, v.alarm,
                       v.model_dump_json(by_alias=True)))

    def add_alarm(self, a: Alarm) -> None:
        with self.conn() as c:
            c.execute("INSERT OR IGNORE INTO alarms (alarm_id, passage_id, site, axle_index, side, tier, "
                      "tier_rank, t_s, reason) VALUES (?,?,?,?,?,?,?,?,?)",
                      (a.alarm_id, a.passage_id, a.site, a.axle_index, a.side, a.tier,
                       ALARM_TIERS.index(a.tier), a.t_s, a.reason))

    def add_recording(self, r: dict) -> None:
        with self.conn() as c:
            c.execute("INSERT OR REPLACE INTO recordings VALUES (?,?,?,?,?,?,?,?)",
                      (r["passage_id"], r["site"], r["path"], r["t_start_s"], r["t_end_s"],
                       r["axle_count"], r["alarms"], r.get("train_id")))

    # -- reads -------------------------------------------------------------------------------
    def alarms(self, *, site=None, tier=None, state=None, since=None, until=None,
               sort="newest", limit=100, offset=0) -> list[dict]:
        where, args = [], []
        for col, val in (("site", site), ("tier", tier), ("state", state)):
            if val is not None:
                where.append(f"{col} = ?")
                args.append(val)
        if since is not None:
            where.append("t_s >= ?")
            args.append(since)
        if until is not None:
            where.append("t_s < ?")
            args.append(until)
        order = "tier_rank DESC, t_s DESC" if sort == "worst" else "t_s DESC, alarm_id"
        sql = (f"SELECT * FROM alarms {'WHERE ' + ' AND '.join(where) if where else ''} "
               f"ORDER BY {order} LIMIT ? OFFSET ?")
        rows = self.conn().execute(sql, (*args, limit, offset)).fetchall()
        return [{k: r[k] for k in r.keys() if k != "tier_rank"} for r in rows]

    def passages(self, *, site=None, limit=100, offset=0) -> list[dict]:
        sql = "SELECT record FROM passages " + ("WHERE site = ? " if site else "") + \
              "ORDER BY t_start_s DESC LIMIT ? OFFSET ?"
        args = ((site,) if site else ()) + (limit, offset)
        return [json.loads(r["record"]) for r in self.conn().execute(sql, args)]

    def passage(self, passage_id: str) -> PassageRecord | None:
        row = self.conn().execute("SELECT record FROM passages WHERE passage_id = ?", (passage_id,)).fetchone()
        return PassageRecord.model_validate_json(row["record"]) if row else None

    def verdicts(self, passage_id: str) -> list[WheelVerdict]:
        rows = self.conn().execute("SELECT verdict FROM verdicts WHERE passage_id = ? "
                                   "ORDER BY axle_index, side", (passage_id,)).fetchall()
        return [WheelVerdict.model_validate_json(r["verdict"]) for r in rows]

    def recordings(self, *, site=None, limit=100, offset=0) -> list[dict]:
        sql = "SELECT * FROM recordings " + ("WHERE site = ? " if site else "") + \
              "ORDER BY t_start_s DESC LIMIT ? OFFSET ?"
        args = ((site,) if site else ()) + (limit, offset)
        return [dict(r) for r in self.conn().execute(sql, args)]
