"""Fan-out of new events to server-sent-event clients, never blocking the ingest thread.

Each client has a bounded queue living in the server's event loop.  The ingest thread
hands events over with ``call_soon_threadsafe`` and returns at once.  A client whose queue
is full (it reads slower than events arrive) loses its queue: it gets one ``overflow``
marker, the stream tells it so and ends, and the client resumes from the store's event
log with ``Last-Event-ID``.
"""

from __future__ import annotations

import asyncio
import threading

from services.api.store import Event

OVERFLOW = None  # queue marker: this client fell behind


class Subscriber:
    """One SSE client's bounded queue (create it inside the event loop)."""

    def __init__(self, maxsize: int):
        self.loop = asyncio.get_running_loop()
        self.queue: asyncio.Queue[Event | None] = asyncio.Queue(maxsize)
        self.overflowed = False

    def _offer(self, events: list[Event]) -> None:
        if self.overflowed:
            return
        for e in events:
            try:
                self.queue.put_nowait(e)
            except asyncio.QueueFull:
                self.overflowed = True
                while not self.queue.empty():
                    self.queue.get_nowait()
                self.queue.put_nowait(OVERFLOW)
                return


class Broker:
    """Thread-safe registry of SSE clients; ``publish`` may be called from any thread."""

    def __init__(self, queue_size: int = 256):
        self.queue_size = queue_size
        self._subscribers: set[Subscriber] = set()
        self._lock = threading.Lock()
        self.dropped_clients = 0

    def subscribe(self) -> Subscriber:
        sub = Subscriber(self.queue_size)
        with self._lock:
            self._subscribers.add(sub)
        return sub

    def unsubscribe(self, sub: Subscriber) -> None:
        with self._lock:
            self._subscribers.discard(sub)
            if sub.overflowed:
                self.dropped_clients += 1

    def clients(self) -> int:
        with self._lock:
            return len(self._subscribers)

    def publish(self, events: list[Event]) -> None:
        if not events:
            return
        with self._lock:
            subscribers = list(self._subscribers)
        for sub in subscribers:
            try:
                sub.loop.call_soon_threadsafe(sub._offer, events)
            except RuntimeError:  # that client's loop has closed
                self.unsubscribe(sub)
