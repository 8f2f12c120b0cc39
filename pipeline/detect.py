"""One passage in, one verdict per wheel out: the flat detector, the polygon detector and
the alarm policy, run in a fixed order so that live workers, ``trackside analyze`` and
``trackside replay`` give identical verdicts for identical inputs."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

from pydantic import BaseModel, ConfigDict, Field

from pipeline.alarm_policy import AlarmPolicy, wheel_tier
from pipeline.flat import FlatParams, FlatSiteState, detect_flats
from pipeline.polygon import PolygonParams, PolygonSiteState, detect_polygons
from schemas.layout import Layout
from schemas.messages import Alarm, PassageRecord, WheelVerdict, WheelWindow, alarm_id


class DetectorConfig(BaseModel):
    """Everything that decides a verdict; recorded with every passage."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    flat: FlatParams = Field(default_factory=FlatParams)
    polygon: PolygonParams = Field(default_factory=PolygonParams)
    alarm_policy: AlarmPolicy = Field(default_factory=AlarmPolicy)

    def version(self) -> str:
        """Content hash: two configurations with the same version decide identically."""
        return hashlib.sha256(self.model_dump_json().encode()).hexdigest()[:12]


@dataclass
class SiteState:
    """What a site's detectors have learned from earlier trains."""

    flat: FlatSiteState | None = None
    polygon: PolygonSiteState | None = None

    def to_json(self) -> dict:
        return {"flat": self.flat.to_json() if self.flat else None,
                "polygon": self.polygon.to_json() if self.polygon else None}

    @classmethod
    def from_json(cls, data: dict) -> SiteState:
        return cls(flat=FlatSiteState.from_json(data["flat"]) if data.get("flat") else None,
                   polygon=PolygonSiteState.from_json(data["polygon"]) if data.get("polygon") else None)


@dataclass
class DetectionResult:
    verdicts: list[WheelVerdict]
    alarms: list[Alarm]
    site_state: SiteState
    evidence: dict[tuple[int, str], dict] = field(default_factory=dict)


def detect_passage(layout: Layout, passage: PassageRecord, windows: list[WheelWindow],
                   config: DetectorConfig, site_state: SiteState | None,
                   software_version: str, train: dict | None = None) -> DetectionResult:
    windows = sorted(windows, key=lambda w: (w.header.axle_index, w.header.side))
    state = site_state or SiteState()
    flats, flat_state = detect_flats(layout, passage, windows, config.flat, state.flat)
    polygons, polygon_state = detect_polygons(layout, passage, windows, config.polygon,
                                              state.polygon, train=train)
    config_version = config.version()
    policy = config.alarm_policy.for_context(passage.site, (train or {}).get("vehicle_type"))
    verdicts: list[WheelVerdict] = []
    alarms: list[Alarm] = []
    evidence: dict[tuple[int, str], dict] = {}
    for w in windows:
        key = (w.header.axle_index, w.header.side)
        f = flats[key]
        p = polygons[key]
        tier, reason = wheel_tier(f.flat, p.polygon, policy)
        axle = next(a for a in passage.axles if a.index == w.header.axle_index)
        verdicts.append(WheelVerdict(
            passage_id=passage.passage_id, site=passage.site, axle_index=w.header.axle_index,
            side=w.header.side, rail=w.header.rail, t_s=axle.t_s, speed_kmh=axle.speed_kmh,
            static_load_kN=f.static_load_kN, peak_dynamic_load_kN=f.peak_dynamic_load_kN,
            dynamic_ratio=f.dynamic_ratio, flat=f.flat, polygon=p.polygon, alarm=tier,
            software_version=software_version, config_version=config_version))
        evidence[key] = {"flat": f.evidence, "polygon_spectrum": p.spectrum}
        if tier != "none":
            alarms.append(Alarm(alarm_id=alarm_id(passage.passage_id, w.header.axle_index, w.header.side),
                                passage_id=passage.passage_id, site=passage.site,
                                axle_index=w.header.axle_index, side=w.header.side, tier=tier,
                                t_s=axle.t_s, reason=reason))
    return DetectionResult(verdicts, alarms, SiteState(flat_state, polygon_state), evidence)
