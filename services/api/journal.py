"""Append-only journal of the operators' writes that the recordings do not hold.

Acknowledgements and configuration changes are made through the API, not by a detector,
so no recording carries them: a store rebuilt from the recordings replays them from this
journal.  One JSON object per line, appended and ``fsync``'d before the store commits the
same write, so an answered request is on disk even if the database is lost::

    {"kind": "ack", "alarm_id": "...", "operator": "J. Doe", "comment": "...", "t_s": 1797149800.1}
    {"kind": "config", "change": {<trackside.config_change/1>}}
"""

from __future__ import annotations

import json
import logging
import os
import threading
from pathlib import Path

logger = logging.getLogger(__name__)


class Journal:
    """The journal file at ``path`` (created on the first append)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._lock = threading.Lock()

    def append(self, entry: dict) -> None:
        """Write one entry and ``fsync`` it (and, for a new file, its directory)."""
        line = json.dumps(entry, separators=(",", ":"), ensure_ascii=False) + "\n"
        with self._lock:
            new = not self.path.exists()
            with open(self.path, "ab") as f:
                # A crash mid-write leaves a line without its newline: end it, so the torn
                # line is skipped on reading instead of swallowing this one.
                if f.tell() and not self._ends_with_newline():
                    line = "\n" + line
                f.write(line.encode())
                f.flush()
                os.fsync(f.fileno())
            if new:
                fd = os.open(self.path.parent, os.O_RDONLY)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)

    def _ends_with_newline(self) -> bool:
        with open(self.path, "rb") as f:
            f.seek(-1, os.SEEK_END)
            return f.read(1) == b"\n"

    def entries(self) -> list[dict]:
        """Every readable entry in the order written; a torn or garbled line is skipped and logged."""
        if not self.path.exists():
            return []
        out = []
        with open(self.path, encoding="utf-8", errors="replace") as f:
            for number, line in enumerate(f, 1):
                if not line.strip():
                    continue
                try:
                    entry = json.loads(line)
                except json.JSONDecodeError as err:
                    logger.warning("%s line %d is not JSON (%s): skipped", self.path, number, err)
                    continue
                if isinstance(entry, dict):
                    out.append(entry)
                else:
                    logger.warning("%s line %d is not a JSON object: skipped", self.path, number)
        return out
