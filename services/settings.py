"""Service configuration: a TOML file, then ``TRACKSIDE_*`` environment variables, then
command-line flags, each overriding the one before; validated by pydantic so a wrong value
stops the service at start with a message naming the field and where it came from.

Example ``/etc/trackside/trackside.toml`` (a complete one: deploy/trackside.toml)::

    connect = ["tcp/127.0.0.1:7447"]
    data_dir = "/var/lib/trackside"
    layout = "/etc/trackside/layout.json"
    # a detector worker serving two sites; without `layouts` it serves `layout`
    layouts = ["/etc/trackside/site-a.json", "/etc/trackside/site-b.json"]
    max_passage_s = 660

Every field is also ``TRACKSIDE_<FIELD>`` in the environment; list fields (``connect``,
``layouts``) take comma-separated values there.
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path
from typing import get_origin

from pydantic import BaseModel, ConfigDict, Field, SecretStr, ValidationError, field_validator

from services.transport import DEFAULT_HUB, check_endpoint

ENV_PREFIX = "TRACKSIDE_"


class SettingsError(ValueError):
    """Configuration that cannot be used; the message names the field and its source."""


class Settings(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    connect: list[str] = Field(default_factory=lambda: [DEFAULT_HUB], min_length=1,
                               description="Zenoh endpoints of the hub/router this service is a client of")
    data_dir: Path = Field(default=Path("data"), description="recordings, store and learned state")
    layout: Path | None = Field(default=None, description="layout.json of the site; default: packaged hybrid layout")
    layouts: list[Path] = Field(default_factory=list,
                                description="detector worker: layout.json of every site it serves; empty: `layout`")
    instance: str | None = Field(default=None, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$",
                                 description="detector worker: its name on the bus (one key chunk), unique and "
                                             "stable across restarts; default: host-pid")
    max_passage_s: float = Field(default=660.0, gt=0,
                                 description="detector worker: a passage whose end has not come this long after "
                                             "its start is finished without verdicts (above the segmentation's "
                                             "own 600 s limit)")
    train: Path | None = Field(default=None, description="trackside.train/1 facts about the trains, if known")
    api_host: str = Field(default="127.0.0.1", description="address the API binds to")
    api_port: int = Field(default=8000, ge=1, le=65535)
    api_key: SecretStr | None = Field(default=None, min_length=16,
                                      description="key for API writes (acknowledgements); none: writes refused")
    api_protect_reads: bool = Field(default=False, description="reads need the API key too")
    retention_max_age_days: float | None = Field(default=365.0, gt=0,
                                                 description="recordings older than this are deleted (API)")
    retention_max_total_gb: float | None = Field(default=100.0, gt=0,
                                                 description="disk budget of the recordings (API)")

    @field_validator("connect")
    @classmethod
    def _loopback(cls, endpoints: list[str]) -> list[str]:
        return [check_endpoint(e) for e in endpoints]


def _from_env(environ) -> dict:
    out: dict = {}
    for name, info in Settings.model_fields.items():
        raw = environ.get(ENV_PREFIX + name.upper())
        if raw is not None:
            is_list = get_origin(info.annotation) is list
            out[name] = [e.strip() for e in raw.split(",") if e.strip()] if is_list else raw
    return out


def load_settings(config_file: Path | None = None, environ=None, **overrides) -> Settings:
    environ = os.environ if environ is None else environ
    layers: list[tuple[str, dict]] = []
    config_file = config_file or (Path(environ["TRACKSIDE_CONFIG"]) if environ.get("TRACKSIDE_CONFIG") else None)
    if config_file is not None:
        try:
            layers.append((str(config_file), tomllib.loads(Path(config_file).read_text())))
        except FileNotFoundError:
            raise SettingsError(f"{config_file}: no such configuration file") from None
        except tomllib.TOMLDecodeError as err:
            raise SettingsError(f"{config_file}: not valid TOML: {err}") from None
    layers.append(("environment", _from_env(environ)))
    layers.append(("command line", {k: v for k, v in overrides.items() if v is not None}))
    merged: dict = {}
    source: dict[str, str] = {}
    for name, layer in layers:
        merged.update(layer)
        source.update({k: name for k in layer})
    try:
        return Settings.model_validate(merged)
    except ValidationError as err:
        first = err.errors()[0]
        field = str(first["loc"][0]) if first["loc"] else "(top level)"
        where = source.get(field, "defaults")
        path = ".".join(str(p) for p in first["loc"]) or field  # e.g. layouts.1
        raise SettingsError(f"configuration field {path!r} (from {where}): {first['msg']}") from None
