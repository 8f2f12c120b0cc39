"""What every service process shares: logging, stop signals, counters, rate-limited logs."""

from __future__ import annotations

import ctypes
import gc
import logging
import os
import signal
import sys
import threading
import time
from collections import Counter

SOFTWARE_VERSION = "0.1.0"


def setup_logging(name: str) -> logging.Logger:
    level = os.environ.get("TRACKSIDE_LOG_LEVEL", "INFO").upper()
    logging.basicConfig(level=level, stream=sys.stderr,
                        format=f"%(asctime)s {name} %(levelname)s %(name)s: %(message)s")
    return logging.getLogger(f"trackside.{name}")


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM: the service's loop ends and it finishes its files."""
    stop = threading.Event()

    def _handler(signum, _frame):
        stop.set()

    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)
    return stop


def freeze_startup_objects() -> None:
    """Keep what start-up created (modules, layout, configuration, site state: ~80k objects)
    out of the cyclic garbage collector's full passes.  Each pass over them took ~30 ms on
    this machine, inside whichever call happened to trigger it (a wheel's release: half the
    50 ms a verdict may take).  They live as long as the process, so nothing is lost."""
    gc.collect()
    gc.freeze()


def die_with_parent() -> None:
    """Linux: deliver SIGTERM to this process when its parent dies, so that a killed
    ``trackside up`` leaves no orphans.  Used as ``preexec_fn`` of child processes."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        PR_SET_PDEATHSIG = 1
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass


class Counters:
    """Thread-safe event counters, exposed on /metrics and in the logs."""

    def __init__(self) -> None:
        self._c: Counter[str] = Counter()
        self._lock = threading.Lock()

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._c[name] += n

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._c)


class ThrottledLog:
    """Logs a recurring problem at most once per interval, with the count since the last line."""

    def __init__(self, logger: logging.Logger, interval_s: float = 60.0):
        self.logger = logger
        self.interval_s = interval_s
        self._last: dict[str, float] = {}
        self._pending: Counter[str] = Counter()

    def warn(self, kind: str, message: str) -> None:
        self._pending[kind] += 1
        now = time.monotonic()
        if now - self._last.get(kind, -1e18) >= self.interval_s:
            self.logger.warning("%s (%d time(s) since last report): %s", kind, self._pending[kind], message)
            self._pending[kind] = 0
            self._last[kind] = now
