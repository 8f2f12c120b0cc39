"""Zenoh key expressions, built in one place (see docs/architecture.md for the plan).

Grammar: ``trackside/<site>/<stage>/...``, lowercase, no leading slash, wildcards only on
the subscribing side.  ``passage_key`` is the compact UTC start time of a passage.
"""

from __future__ import annotations

import re
from datetime import datetime, timezone

ROOT = "trackside"
_SITE = re.compile(r"^[a-z0-9][a-z0-9_-]*$")


def _site(site: str) -> str:
    if not _SITE.match(site):
        raise ValueError(f"site name {site!r} must be lowercase letters, digits, '-' or '_'")
    return site


def raw(site: str, group: str) -> str:
    return f"{ROOT}/{_site(site)}/raw/{group}"


def passage_start(site: str, pkey: str) -> str:
    return f"{ROOT}/{_site(site)}/passage/{pkey}/start"


def passage(site: str, pkey: str) -> str:
    return f"{ROOT}/{_site(site)}/passage/{pkey}"


def passage_progress(site: str, pkey: str) -> str:
    """``trackside.passage_progress/1`` while the train is on the array."""
    return f"{ROOT}/{_site(site)}/passage/{pkey}/progress"


def detector_config(site: str) -> str:
    """``trackside.config_change/1``: the detector configuration in force from now on."""
    return f"{ROOT}/{_site(site)}/config/detect"


def describer(site: str) -> str:
    """``trackside.train_announcement/1`` from a train describer or RFID reader."""
    return f"{ROOT}/{_site(site)}/describer"


def wheel(site: str, pkey: str, axle: int, side: str) -> str:
    return f"{ROOT}/{_site(site)}/wheel/{pkey}/{axle}/{side}"


def verdict(site: str, pkey: str, axle: int, side: str) -> str:
    return f"{ROOT}/{_site(site)}/verdict/{pkey}/{axle}/{side}"


def alarm(site: str, pkey: str, axle: int, side: str) -> str:
    return f"{ROOT}/{_site(site)}/alarm/{pkey}/{axle}/{side}"


def recording(site: str, pkey: str) -> str:
    return f"{ROOT}/{_site(site)}/recording/{pkey}"


def truth(site: str, pkey: str) -> str:
    return f"{ROOT}/{_site(site)}/truth/{pkey}"


def alive(site: str, role: str, instance: str) -> str:
    """Liveliness token of a running service instance (role: segment, detect, api, sim)."""
    return f"{ROOT}/{_site(site)}/alive/{role}/{instance}"


def metrics(site: str, role: str, instance: str) -> str:
    """Periodic JSON snapshot of a service instance's counters (for the API's /metrics)."""
    return f"{ROOT}/{_site(site)}/metrics/{role}/{instance}"


def alive_prefix(site: str) -> str:
    return f"{ROOT}/{_site(site)}/alive/**"


def claim(site: str, pkey: str, instance: str) -> str:
    """Liveliness token of one detector worker's claim on one passage."""
    return f"{ROOT}/{_site(site)}/claim/{pkey}/{instance}"


def claim_prefix(site: str) -> str:
    return f"{ROOT}/{_site(site)}/claim/**"


def alive_any_site(role: str) -> str:
    """Liveliness expression of every live instance of ``role``, all sites."""
    return f"{ROOT}/*/alive/{role}/*"


def detect_state(site: str) -> str:
    """Where the owner of a passage publishes the site's learned detector state."""
    return f"{ROOT}/{_site(site)}/state/detect"


def stage(site: str, name: str) -> str:
    """Everything of one stage of one site, e.g. ``trackside/<site>/verdict/**``."""
    return f"{ROOT}/{_site(site)}/{name}/**"


def listener_probe(site: str) -> str:
    """A publisher whose matching status tells a worker whether anyone listens to verdicts."""
    return f"{ROOT}/{_site(site)}/verdict/listener-probe"


def all_sites(stage: str) -> str:
    """Subscriber expression for one stage of every site, e.g. ``trackside/*/verdict/**``."""
    return f"{ROOT}/*/{stage}/**"


def passage_id(site: str, t_start_s: float) -> str:
    """``<site>/<UTC ISO time, ms>`` of a passage that started at ``t_start_s`` (Unix s)."""
    t = datetime.fromtimestamp(round(t_start_s, 3), tz=timezone.utc)
    return f"{site}/{t.strftime('%Y-%m-%dT%H:%M:%S.')}{t.microsecond // 1000:03d}Z"


def passage_key(pid: str) -> str:
    """Compact key chunk for a passage id: ``20261213T081502120Z``."""
    iso = pid.split("/", 1)[1]
    return iso.replace("-", "").replace(":", "").replace(".", "")
