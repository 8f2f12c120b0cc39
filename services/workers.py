"""Sharing passages between detector workers with Zenoh's own mechanisms, no coordinator.

Every worker that has seen a passage start declares a liveliness *claim* token
``trackside/<site>/claim/<passage_key>/<instance>`` for as long as it buffers that passage.
Every worker keeps the live claims through one liveliness subscriber per site (with
history, so a worker that starts late learns the claims already declared).  The owner of a
passage is the claimant with the highest rendezvous weight (highest-random-weight hashing
of passage id and instance name): every worker computes the same owner from the same
claim set, without talking to the others.  When a worker dies its tokens vanish, the
survivors recompute, and the new owner finishes the passage from its own buffers.  A
worker that starts mid-passage never saw that passage's start, so it never claims it and
cannot become its owner.  See docs/distributed.md.
"""

from __future__ import annotations

import hashlib
import logging
import shutil
import struct
import threading
from collections.abc import Iterable, Iterator
from pathlib import Path

import zenoh

from schemas import keys
from services.recorder import recover_unfinished

logger = logging.getLogger(__name__)


def rendezvous_owner(passage_id: str, instances: Iterable[str]) -> str | None:
    """The instance with the highest rendezvous weight for ``passage_id`` (``None`` if none).

    The weight is the first 8 bytes of BLAKE2b(passage id, instance): stable across
    processes and machines (Python's ``hash`` is salted per process).
    """
    def weight(instance: str) -> tuple[int, str]:
        digest = hashlib.blake2b(f"{passage_id}\x00{instance}".encode(), digest_size=8).digest()
        return int.from_bytes(digest, "big"), instance

    return max(instances, key=weight, default=None)


class ClaimBook:
    """Live claims of every passage of the subscribed sites, kept from liveliness samples.

    The liveliness callback (Zenoh's thread) only updates a dict under a lock; the worker's
    loop reads the claimants of its open passages at every review.
    """

    def __init__(self) -> None:
        self._claims: dict[tuple[str, str], set[str]] = {}
        self._lock = threading.Lock()

    def callback(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        if len(parts) != 5:
            return
        _root, site, _claim, pkey, instance = parts
        with self._lock:
            holders = self._claims.setdefault((site, pkey), set())
            if sample.kind == zenoh.SampleKind.PUT:
                holders.add(instance)
            else:
                holders.discard(instance)
                if not holders:
                    del self._claims[(site, pkey)]

    def holders(self, site: str, pkey: str) -> set[str]:
        with self._lock:
            return set(self._claims.get((site, pkey), ()))


def live_detect_instances(session: zenoh.Session, timeout_s: float = 1.0) -> set[str]:
    """Instance names of the detector workers alive on the bus now."""
    out = set()
    for reply in session.liveliness().get(keys.alive_any_site("detect"), timeout=timeout_s):
        if reply.ok is not None:
            out.add(str(reply.ok.key_expr).rsplit("/", 1)[1])
    return out


def recover_dead_spools(spool_root: Path, recordings_root: Path, live: set[str],
                        final_path_of) -> list[Path]:
    """Finish what dead workers left in their spool folders ``spool_root/<instance>/``.

    A spool file is a passage's recording while its owner writes it.  A dead owner's
    passage was usually taken over and finished by another worker: when the finished file
    exists the spool is deleted; otherwise the spool's complete chunks are kept
    (``recover_unfinished``) and moved to where the recording belongs, so no recorded raw
    data is lost.  ``final_path_of(spool_file_name) -> Path`` maps a spool file to its place.
    Returns the recordings moved into place.
    """
    moved = []
    if not spool_root.is_dir():
        return moved
    for folder in sorted(p for p in spool_root.iterdir() if p.is_dir() and p.name not in live):
        # Raw spools (*.raw) only mattered to the dead worker's possible takeovers.
        recover_unfinished(folder)
        for spooled in sorted(folder.glob("*.mcap")):
            final = final_path_of(spooled.name)
            if final.exists():
                logger.info("spool %s of dead worker %s: passage was finished by another worker, "
                            "deleted", spooled.name, folder.name)
                spooled.unlink()
                continue
            final.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(spooled, final)
            logger.warning("spool %s of dead worker %s: nobody finished the passage; its raw data "
                           "kept as %s (no verdicts)", spooled.name, folder.name, final)
            moved.append(final)
        shutil.rmtree(folder, ignore_errors=True)
    return moved


# Each spooled payload is preceded by its length.
_SPOOL_LENGTH = struct.Struct("<I")


class RawSpool:
    """The raw batches of one open passage, appended to a file instead of kept in memory.

    Every claimant spools every batch of the passage (about 0.9 MB/s per site), so memory
    does not grow with the length of a train, and whoever becomes owner can write the whole
    passage's file from its own disk.  Records are length-prefixed ``trackside.frames/1``
    payloads (each carries its group and time).
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self.count = 0

    def append(self, payload: bytes) -> None:
        self._file.write(_SPOOL_LENGTH.pack(len(payload)))
        self._file.write(payload)
        self.count += 1

    def __iter__(self) -> Iterator[bytes]:
        """Every payload appended so far, in order."""
        reader = self.reader()
        try:
            for _ in range(self.count):  # one at a time: a long train is never all in memory
                yield from reader.take(1)
        finally:
            reader.close()

    def reader(self) -> SpoolReader:
        """A reader from the first payload on that resumes where it stopped."""
        return SpoolReader(self)

    def flush(self) -> None:
        self._file.flush()

    def delete(self) -> None:
        self._file.close()
        self.path.unlink(missing_ok=True)


class SpoolReader:
    """Reads a :class:`RawSpool`'s payloads in order, a few at a time, while it grows: the
    owner copies the spooled margin into the recording between messages instead of all at
    once, so the verdicts of windows arriving meanwhile are not held up behind it."""

    def __init__(self, spool: RawSpool):
        self._spool = spool
        self._file = open(spool.path, "rb")
        self.taken = 0

    @property
    def pending(self) -> int:
        """Payloads appended and not yet taken."""
        return self._spool.count - self.taken

    def take(self, limit: int | None = None) -> list[bytes]:
        """Up to ``limit`` (default: all) of the pending payloads, in order."""
        self._spool.flush()
        n = self.pending if limit is None else min(limit, self.pending)
        out = []
        for _ in range(n):
            (length,) = _SPOOL_LENGTH.unpack(self._file.read(_SPOOL_LENGTH.size))
            out.append(self._file.read(length))
        self.taken += n
        return out

    def skip(self, payload: bytes) -> None:
        """Pass over the next pending payload, which the caller already holds as ``payload``."""
        self._file.seek(_SPOOL_LENGTH.size + len(payload), 1)
        self.taken += 1

    def close(self) -> None:
        self._file.close()
