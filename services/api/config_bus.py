"""The detector configuration on the bus.

A change made through the API is put on ``trackside/<site>/config/detect``; a queryable on
``trackside/*/config/**`` answers with each site's latest change, so a worker that starts
later, or was away when the change was put, fetches the configuration in force.  When the
API (re)connects it puts every site's latest change again, for workers that missed it
while the API was away; a worker already running that version ignores the repeat.
"""

from __future__ import annotations

import logging
import threading

import zenoh

from schemas import keys
from schemas.messages import ConfigChange, dumps
from services.api.store import Store

logger = logging.getLogger(__name__)


class ConfigBus:
    """Publishes configuration changes and answers queries for the ones in force."""

    def __init__(self, store: Store):
        self.store = store
        self._session: zenoh.Session | None = None
        self._lock = threading.Lock()

    def attach(self, session: zenoh.Session) -> list:
        """Serve and re-publish the latest changes on ``session``; returns what to undeclare."""
        queryable = session.declare_queryable(keys.all_sites("config"), self._answer)
        with self._lock:
            self._session = session
        for change in self.store.latest_config_changes():
            self.publish(change)
        return [queryable]

    def detach(self) -> None:
        with self._lock:
            self._session = None

    def publish(self, change: ConfigChange) -> bool:
        """Put ``change`` on its site's key; False when there is no session yet."""
        with self._lock:
            session = self._session
            if session is None:
                return False
            session.put(keys.detector_config(change.site), dumps(change))
        return True

    def _answer(self, query: zenoh.Query) -> None:
        try:
            for change in self.store.latest_config_changes():
                key = keys.detector_config(change.site)
                if query.key_expr.intersects(zenoh.KeyExpr(key)):
                    query.reply(key, dumps(change))
        except Exception as err:  # a failed answer must not kill Zenoh's callback thread
            logger.warning("configuration query %s not answered: %s", query.key_expr, err)
