"""One passage in, one verdict per wheel out: the flat detector, the polygon detector and
the alarm policy, run in a fixed order so that live workers, ``trackside analyze`` and
``trackside replay`` give identical verdicts for identical inputs.

:class:`PassageDetector` takes a passage's messages as they come and releases early
verdicts (final flat part, pending polygon) per axle by the rule of
:mod:`pipeline.flat.passage`; :func:`detect_passage` is the same class fed every window and
finished, so batch and streaming verdicts are one code path."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

from pydantic import BaseModel, ConfigDict, Field

from pipeline.alarm_policy import AlarmPolicy, wheel_tier
from pipeline.flat import FlatParams, FlatPassage, FlatSiteState, FlatWheelResult, context_distance_m
from pipeline.polygon import PolygonParams, PolygonSiteState, detect_polygons
from schemas.layout import Layout
from schemas.messages import (Alarm, FlatResult, PassageProgress, PassageRecord, PassageStarted, PolygonResult, WheelVerdict,
                             WheelWindow, alarm_id)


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


@dataclass
class EarlyVerdicts:
    """Verdicts released before the passage end, sorted by (axle, side).

    ``verdicts[i].polygon.status == "pending"`` and the alarm tier is that of the flat part
    alone; ``alarms`` holds one per verdict whose tier is not ``none``.
    """

    verdicts: list[WheelVerdict] = field(default_factory=list)
    alarms: list[Alarm] = field(default_factory=list)
    evidence: dict[tuple[int, str], dict] = field(default_factory=dict)


PENDING_POLYGON = PolygonResult(status="pending", detected=False,
                                reason="the polygon verdict follows when the train has left")


class PassageDetector:
    """Detection of one passage from its messages, in any interleaving.

    Parameters
    ----------
    layout : Layout
    started : PassageStarted
    config : DetectorConfig
    site_state : SiteState or None
        What the site learned from earlier passages.
    software_version : str
    train : dict or None
        Optional ``trackside.train/1`` facts (vehicle type for the alarm policy, diameters).
    """

    def __init__(self, layout: Layout, started: PassageStarted, config: DetectorConfig,
                 site_state: SiteState | None, software_version: str, train: dict | None = None):
        self.layout = layout
        self.started = started
        self.config = config
        self.site_state = site_state or SiteState()
        self.software_version = software_version
        self.train = train
        self._config_version = config.version()
        self._policy = config.alarm_policy.for_context(started.site, (train or {}).get("vehicle_type"))
        self._flats = FlatPassage(layout, started, config.flat, self.site_state.flat)
        self._windows: list[WheelWindow] = []

    def add_window(self, window: WheelWindow) -> EarlyVerdicts:
        """Take one wheel window; returns the verdicts it released."""
        released = self._flats.add_window(window)
        self._windows.append(window)
        return self._early(released)

    def add_progress(self, progress: PassageProgress) -> EarlyVerdicts:
        """Take one progress message; returns the verdicts it released."""
        return self._early(self._flats.add_progress(progress))

    def finish(self, passage: PassageRecord) -> DetectionResult:
        """Every wheel's final verdict (flat parts of early verdicts unchanged), alarms, new site state."""
        flats, flat_state = self._flats.finish(passage)
        windows = sorted(self._windows, key=lambda w: (w.header.axle_index, w.header.side))
        polygons, polygon_state = detect_polygons(self.layout, passage, windows, self.config.polygon,
                                                  self.site_state.polygon, train=self.train)
        axles = {a.index: a for a in passage.axles}
        polygon_verdicts = masked_by_flats({k: p.polygon for k, p in polygons.items()},
                                           {k: f.flat for k, f in flats.items()},
                                           {a.index: (a.t_s, a.speed_kmh / 3.6) for a in passage.axles},
                                           context_distance_m(self.config.flat))
        result = DetectionResult([], [], SiteState(flat_state, polygon_state))
        for w in windows:
            key = (w.header.axle_index, w.header.side)
            axle = axles[key[0]]
            verdict, alarm = self._verdict(w, flats[key], polygon_verdicts[key], axle.t_s, axle.speed_kmh)
            result.verdicts.append(verdict)
            result.alarms += alarm
            result.evidence[key] = {"flat": flats[key].evidence, "polygon_spectrum": polygons[key].spectrum}
        return result

    def _early(self, released: dict[tuple[int, str], FlatWheelResult]) -> EarlyVerdicts:
        early = EarlyVerdicts()
        headers = {(w.header.axle_index, w.header.side): w for w in self._windows}
        for key in sorted(released):
            w = headers[key]
            verdict, alarm = self._verdict(w, released[key], PENDING_POLYGON, w.header.t_center_s,
                                           w.header.speed_kmh)
            early.verdicts.append(verdict)
            early.alarms += alarm
            early.evidence[key] = {"flat": released[key].evidence}
        return early

    def _verdict(self, window: WheelWindow, f: FlatWheelResult, polygon: PolygonResult, t_s: float,
                 speed_kmh: float) -> tuple[WheelVerdict, list[Alarm]]:
        h = window.header
        tier, reason = wheel_tier(f.flat, polygon, self._policy)
        verdict = WheelVerdict(
            passage_id=h.passage_id, site=h.site, axle_index=h.axle_index, side=h.side, rail=h.rail,
            t_s=t_s, speed_kmh=speed_kmh, static_load_kN=f.static_load_kN,
            peak_dynamic_load_kN=f.peak_dynamic_load_kN, dynamic_ratio=f.dynamic_ratio, flat=f.flat,
            polygon=polygon, alarm=tier, software_version=self.software_version,
            config_version=self._config_version)
        if tier == "none":
            return verdict, []
        return verdict, [Alarm(alarm_id=alarm_id(h.passage_id, h.axle_index, h.side), passage_id=h.passage_id,
                               site=h.site, axle_index=h.axle_index, side=h.side, tier=tier, t_s=t_s,
                               reason=reason)]


def masked_by_flats(polygons: dict[tuple[int, str], PolygonResult],
                    flats: dict[tuple[int, str], FlatResult],
                    axle_timing: dict[int, tuple[float, float]] | None = None,
                    reach_m: float = 0.0) -> dict[tuple[int, str], PolygonResult]:
    """Polygon verdicts with those another wheel's flat explains set to ``insufficient_data``.

    A flat strikes the rail once per revolution, and through the axle its impacts put lines
    at the orders of the healthy mate's wheel force, which the polygon detector cannot tell
    from out-of-roundness (the demo's loaded freight read "order 5 at 15 dB" on the mate of a
    0.2 mm flat).  The same impacts ring along the rail into the gratings under the wheels of
    that rail within ``reach_m`` (the bogie neighbour: 2.5 m away, a 0.3 mm flat at 40 km/h
    read as "order 4 at 20.5 dB" on it, bench/events_latency.py), so their polygon verdicts
    are not judged either.  The wheel with the flat keeps its polygon verdict: its tier is the
    worse of the two anyway, and a strong polygon can itself look like a small flat, whose
    verdict must then not hide the polygon's.

    Parameters
    ----------
    polygons, flats : dict of (axle_index, side) to PolygonResult / FlatResult
    axle_timing : dict of axle_index to (t_s, speed m/s), optional
        When each axle passes the array middle, and its speed; the distance along the rail
        between two axles is the first one's speed times their time gap.  Without it only
        axle-mates are masked.
    reach_m : float
        Farthest distance (m) along the rail at which a flat's impacts still ring into a
        wheel's gratings (:func:`pipeline.flat.context_distance_m`).
    """
    flat_wheels = sorted(k for k, f in flats.items() if f.detected)
    out = {}
    for key, polygon in polygons.items():
        axle, side = key
        mate = (axle, "left" if side == "right" else "right")
        if not polygon.detected or key in flat_wheels:
            out[key] = polygon
            continue
        level = "" if polygon.level_db is None else f" at {polygon.level_db:.1f} dB"
        near = _nearest_flat_on_rail(key, flat_wheels, axle_timing) if axle_timing is not None else None
        if mate in flat_wheels:
            cause = f"the flat on the axle-mate ({mate[1]}) strikes once per revolution and puts lines at every order"
        elif near is not None and near[0] <= reach_m:
            cause = (f"the flat on axle {near[1]} {side}, {near[0]:.1f} m away on this rail, strikes once per "
                     "revolution and its impacts ring into this wheel's gratings, putting lines at every order")
        else:
            out[key] = polygon
            continue
        out[key] = PolygonResult(status="insufficient_data", detected=False, diameter_source=polygon.diameter_source,
                                 reason=f"order {polygon.order}{level} not judged: {cause}")
    return out


def _nearest_flat_on_rail(key: tuple[int, str], flat_wheels: list[tuple[int, str]],
                          axle_timing: dict[int, tuple[float, float]]) -> tuple[float, int] | None:
    """(distance m, axle) of the nearest other wheel on ``key``'s side (its rail) with a flat, or None."""
    axle, side = key
    t_s, speed_mps = axle_timing[axle]
    return min(((speed_mps * abs(axle_timing[a][0] - t_s), a) for a, s in flat_wheels if s == side and a != axle),
               default=None)


def detect_passage(layout: Layout, passage: PassageRecord, windows: list[WheelWindow],
                   config: DetectorConfig, site_state: SiteState | None,
                   software_version: str, train: dict | None = None) -> DetectionResult:
    """Batch detection: a :class:`PassageDetector` fed every window (sorted) and finished."""
    started = PassageStarted(passage_id=passage.passage_id, site=passage.site, layout_id=passage.layout_id,
                             t_start_s=passage.t_start_s)
    detector = PassageDetector(layout, started, config, site_state, software_version, train)
    for window in sorted(windows, key=lambda w: (w.header.axle_index, w.header.side)):
        detector.add_window(window)
    return detector.finish(passage)
