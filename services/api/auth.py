"""API-key checks: writes always need the configured key; reads only when configured so.

The key is sent as ``Authorization: Bearer <key>`` or ``X-API-Key: <key>``; when both are
sent, both must be right.  There is no
default key: with none configured every write is refused with a message saying how to
configure one.
"""

from __future__ import annotations

import hmac

from fastapi import HTTPException, Security
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer
from pydantic import SecretStr

HOW_TO_CONFIGURE = ("set api_key in the configuration file (trackside.toml: api_key = \"...\") "
                    "or the TRACKSIDE_API_KEY environment variable, then send it as "
                    "'Authorization: Bearer <key>' or 'X-API-Key: <key>'")

_bearer = HTTPBearer(auto_error=False, description="the configured API key as a bearer token")
_header = APIKeyHeader(name="X-API-Key", auto_error=False, description="the configured API key")


class KeyCheck:
    """Dependencies ``require_write`` (writes) and ``require_key`` (protected reads) for the routes."""

    def __init__(self, api_key: SecretStr | str | None, protect_reads: bool):
        secret = api_key.get_secret_value() if isinstance(api_key, SecretStr) else api_key
        if secret is not None and len(secret) < 16:
            raise ValueError("api_key must be at least 16 characters long")
        if protect_reads and secret is None:
            raise ValueError("protect_reads is set but no api_key is configured: " + HOW_TO_CONFIGURE)
        self._key = secret.encode() if secret is not None else None

    def _check(self, bearer: HTTPAuthorizationCredentials | None, header: str | None) -> None:
        given = [g for g in (header, bearer.credentials if bearer is not None else None) if g is not None]
        if not given:
            raise HTTPException(401, "this request needs the API key: send 'Authorization: Bearer <key>' "
                                     "or 'X-API-Key: <key>'", headers={"WWW-Authenticate": "Bearer"})
        # Every key sent must be the right one: a wrong credential is never outvoted by another.
        if not all(hmac.compare_digest(g.encode(), self._key) for g in given):
            raise HTTPException(401, "the API key is not the configured one", headers={"WWW-Authenticate": "Bearer"})

    def require_write(self, bearer: HTTPAuthorizationCredentials | None = Security(_bearer),
                      header: str | None = Security(_header)) -> None:
        if self._key is None:
            raise HTTPException(403, "writes are disabled because no API key is configured: " + HOW_TO_CONFIGURE)
        self._check(bearer, header)

    def require_key(self, bearer: HTTPAuthorizationCredentials | None = Security(_bearer),
                    header: str | None = Security(_header)) -> None:
        """For protected reads: the key must be configured (checked at start) and given."""
        self._check(bearer, header)
