"""Zenoh sessions for every service, built in one place.

Every config disables multicast scouting and gossip and names explicit TCP endpoints.
Outside ``deploy/`` (real sites, real zenohd routers) endpoints must be on loopback:
:func:`zenoh_config` refuses anything else unless ``allow_remote`` is set by a deployment
config file.

Topology on one machine: one hub session in router mode (``trackside up`` runs it, or
``trackside hub``) listening on ``tcp/127.0.0.1:7447``; every service is a *client* of it.
Zenoh >= 1.9 peers that only connect to a hub do not hear each other; clients behind a
router do.

Zenoh runs subscriber callbacks on its own threads; :class:`SampleQueue` is the only thing
a callback touches: it copies the payload into a bounded queue.  When that queue is full
the callback waits for room, so Zenoh stops reading the link and the publisher's blocking
puts slow down: a slow service slows the interrogator instead of losing frames.  See
docs/distributed.md ("Backpressure") for what that wait holds up.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import re
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Literal

import zenoh

from schemas import keys

logger = logging.getLogger(__name__)

DEFAULT_HUB = "tcp/127.0.0.1:7447"
# A session that has heard nothing from its peer for this long closes the link (Zenoh's
# lease, default 10 s).  A session whose callback waits for room reads nothing meanwhile,
# not even keep-alives, so the lease must outlast the longest wait (SampleQueue.block_s).
LINK_LEASE_S = 30.0
# How long a publisher may be held up by a full subscriber before Zenoh closes the link.
BLOCKED_PUT_CLOSES_LINK_S = 60.0
_LOOPBACK = re.compile(r"^tcp/127\.0\.0\.1:(\d{1,5})$")

Mode = Literal["client", "peer", "router"]


def check_endpoint(endpoint: str, allow_remote: bool = False) -> str:
    m = _LOOPBACK.match(endpoint)
    if m and 0 < int(m.group(1)) < 65536:
        return endpoint
    if allow_remote and endpoint.startswith(("tcp/", "tls/", "quic/")):
        return endpoint
    raise ValueError(f"Zenoh endpoint {endpoint!r} must be tcp/127.0.0.1:PORT on this machine")


def zenoh_config(mode: Mode = "client", listen: list[str] | None = None,
                 connect: list[str] | None = None, allow_remote: bool = False) -> zenoh.Config:
    listen = [check_endpoint(e, allow_remote) for e in (listen or [])]
    connect = [check_endpoint(e, allow_remote) for e in (connect or [])]
    if mode == "client" and not connect:
        raise ValueError("a client session needs at least one endpoint to connect to")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    # Always set listen explicitly: the default is every interface.
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    # Zenoh drops puts under load by default; nothing Trackside publishes may be dropped
    # silently (a lost frame batch is a hole in a recording), so every publication blocks,
    # and a subscriber whose queue is full slows the publisher down (SampleQueue).
    conf.insert_json5("qos/publication", json.dumps(
        [{"key_exprs": [f"{keys.ROOT}/**"], "config": {"congestion_control": "block"}}]))
    # A blocked put closes the whole link after this long (Zenoh's default is 5 s), and so
    # does a lease without news: both must outlast a subscriber's wait for room.
    conf.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close",
                      str(round(BLOCKED_PUT_CLOSES_LINK_S * 1e6)))
    conf.insert_json5("transport/link/tx/lease", str(round(LINK_LEASE_S * 1e3)))
    # A client keeps retrying its hub forever instead of giving up at start.
    if mode == "client":
        conf.insert_json5("connect/exit_on_failure", "false")
        conf.insert_json5("connect/timeout_ms", "-1")
    return conf


def open_session(mode: Mode = "client", listen: list[str] | None = None,
                 connect: list[str] | None = None) -> zenoh.Session:
    conf = zenoh_config(mode, listen, connect)
    logger.info("zenoh %s session: listen=%s connect=%s", mode, listen or [], connect or [])
    return zenoh.open(conf)


@dataclass
class QueuedSample:
    key: str
    payload: bytes
    received: float = field(default_factory=time.monotonic)  # when Zenoh handed it over


@dataclass
class SampleQueue:
    """Bounded, lossless hand-off from Zenoh's callback threads to the service's worker thread.

    When the queue is full, :meth:`callback` waits for room for up to ``block_s`` seconds.
    While it waits Zenoh reads nothing more from the link (TCP flow control then holds
    every sender up to the publisher, whose blocking puts wait), so a service that falls
    behind slows the publisher down instead of losing messages.  A consumer that takes
    nothing for ``block_s`` is wedged: that message is dropped and counted in ``dropped``,
    and so is every following one, without waiting, until the consumer takes something
    again; so a wedged service holds the session's other subscriptions, liveliness and
    queries (and the publisher) up for ``block_s`` at most.

    Parameters
    ----------
    maxsize : messages held before the callback waits.
    block_s : longest wait for room, seconds; below ``LINK_LEASE_S``, after which Zenoh
        would close this session's link instead (it reads nothing while it waits, and so
        hears no keep-alive), losing what is in flight.  The default is above the
        longest a detector worker was seen busy with one passage (11 s: writing a long
        passage's file on two loaded cores, bench/soak_accelerated.py).
    """

    maxsize: int = 10_000
    block_s: float = 15.0
    dropped: int = 0
    _q: queue.Queue = field(init=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False)
    _shedding: bool = field(default=False, init=False)

    def __post_init__(self) -> None:
        if not 0 < self.block_s < LINK_LEASE_S:
            raise ValueError(f"block_s must be in (0, {LINK_LEASE_S:g}) s, got {self.block_s}")
        self._q = queue.Queue(self.maxsize)

    def callback(self, sample: zenoh.Sample) -> None:
        item = QueuedSample(str(sample.key_expr), sample.payload.to_bytes())
        try:
            self._q.put(item, timeout=0.0 if self._shedding else self.block_s)
        except queue.Full:
            with self._lock:
                self.dropped += 1
            if not self._shedding:
                logger.warning("queue full for %.1f s: the consumer is stalled; dropping (and counting) "
                               "until it takes messages again", self.block_s)
            self._shedding = True
        else:
            self._shedding = False

    def get(self, timeout: float) -> QueuedSample | None:
        try:
            return self._q.get(timeout=timeout)
        except queue.Empty:
            return None

    def qsize(self) -> int:
        return self._q.qsize()


def instance_name() -> str:
    """This process's name in liveliness and metrics keys: host and pid."""
    return f"{socket.gethostname()}-{os.getpid()}".lower().replace(".", "-")


def declare_alive(session: zenoh.Session, site: str, role: str) -> zenoh.LivelinessToken:
    """Announce this process as a live ``role`` of ``site`` for as long as the token lives."""
    return session.liveliness().declare_token(keys.alive(site, role, instance_name()))


class CounterPublisher:
    """Publishes a service's counters every ``interval_s`` (called from its own loop)."""

    def __init__(self, session: zenoh.Session, site: str, role: str, snapshot, interval_s: float = 5.0,
                 instance: str | None = None):
        self.instance = instance or instance_name()
        self.key = keys.metrics(site, role, self.instance)
        self.session = session
        self.site, self.role = site, role
        self.snapshot = snapshot
        self.interval_s = interval_s
        self._next = 0.0

    def maybe_publish(self, now_s: float, wall_s: float) -> None:
        if now_s >= self._next:
            self._next = now_s + self.interval_s
            self.session.put(self.key, json.dumps({
                "site": self.site, "role": self.role, "instance": self.instance, "t_s": wall_s,
                "counters": self.snapshot()}))


def alive_roles(session: zenoh.Session, site: str, timeout_s: float = 1.0) -> set[str]:
    """Roles of ``site`` that have a live instance now."""
    roles = set()
    for reply in session.liveliness().get(keys.alive_prefix(site), timeout=timeout_s):
        if reply.ok is not None:
            roles.add(str(reply.ok.key_expr).split("/")[3])
    return roles


def wait_for_roles(session: zenoh.Session, site: str, roles: list[str], stop: threading.Event,
                   poll_s: float = 0.5) -> bool:
    """Block until every role in ``roles`` is alive (True) or ``stop`` is set (False)."""
    missing = set(roles)
    while missing and not stop.is_set():
        missing = set(roles) - alive_roles(session, site)
        if missing:
            logger.info("waiting for %s of site %s", ", ".join(sorted(missing)), site)
            stop.wait(poll_s)
    return not missing
