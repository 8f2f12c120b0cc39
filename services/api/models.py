"""Request and response bodies of the HTTP API (what the OpenAPI schema shows, with examples)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from pipeline.detect import DetectorConfig
from schemas.messages import AlarmTier, Rail, Side

PID_EXAMPLE = "demo-site/2026-12-13T08:15:02.120Z"


class RecordingIndex(BaseModel):
    """The detector's recording index message (``trackside/<site>/recording/<passage_key>``)."""

    model_config = ConfigDict(extra="ignore")

    passage_id: str
    site: str
    path: str = Field(description="MCAP file as the detector wrote it (absolute or relative to its cwd)")
    t_start_s: float
    t_end_s: float
    axle_count: int = Field(ge=0)
    alarms: int = Field(ge=0)
    train_id: str | None = None


class AlarmOut(BaseModel):
    alarm_id: str = Field(description="'<passage_id>/<axle>/<side>'")
    passage_id: str
    site: str
    axle_index: int
    side: Side
    tier: AlarmTier = Field(description="tier after repeat-offender escalation")
    detector_tier: AlarmTier = Field(description="tier the detector gave this passage alone")
    escalation: str | None = Field(description="why the tier was raised, if it was")
    t_s: float
    reason: str
    state: Literal["open", "acknowledged"]
    acked_by: str | None
    ack_comment: str | None
    acked_at_s: float | None
    vehicle: str | None = Field(description="'<train_id>-<vehicle number>' when known")
    axle_in_vehicle: int | None

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "alarm_id": f"{PID_EXAMPLE}/3/left", "passage_id": PID_EXAMPLE, "site": "demo-site",
        "axle_index": 3, "side": "left", "tier": "maintenance", "detector_tier": "watch",
        "escalation": "repeat offender: alarmed on 3 consecutive passages, watch raised to maintenance",
        "t_s": 1797149703.4, "reason": "flat (1 defect(s): 0.08 mm)", "state": "open", "acked_by": None,
        "ack_comment": None, "acked_at_s": None, "vehicle": "EMU-0420-1", "axle_in_vehicle": 3}]})


class AckRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={
        "examples": [{"operator": "J. Doe", "comment": "wheelset booked for re-profiling at depot"}]})

    operator: str = Field(min_length=1, max_length=200, pattern=r"\S", description="who acknowledges")
    comment: str = Field(default="", max_length=2000)


class ReportWheelRow(BaseModel):
    """One wheel of one passage, as a maintenance system wants it (also one CSV row)."""

    passage_id: str
    site: str
    train_id: str | None
    axle_index: int
    side: Side
    rail: Rail
    vehicle: str | None
    axle_in_vehicle: int | None
    speed_kmh: float
    static_load_kN: float | None
    peak_dynamic_load_kN: float | None
    dynamic_ratio: float | None
    flat_status: Literal["judged", "insufficient_data"]
    flat_detected: bool
    flat_defects: list[dict] = Field(description="t_hit_s, depth_mm, length_mm, impact_kN, kind (fresh, "
                                                          "rounded or null) per defect")
    flat_max_depth_mm: float | None
    polygon_status: Literal["judged", "insufficient_data", "pending"] = Field(
        description="pending: the early verdict is out (flat part final), the polygon verdict follows "
                    "when the train has left")
    polygon_detected: bool
    polygon_order: int | None
    polygon_level_db: float | None
    detector_tier: AlarmTier
    alarm: AlarmTier = Field(description="tier after escalation ('none' when no alarm)")
    alarm_state: Literal["open", "acknowledged"] | None
    damage_score: float | None
    config_version: str


class TrainReport(BaseModel):
    passage_id: str
    site: str
    train_id: str | None
    t_start_s: float
    t_end_s: float
    direction: Literal["+x", "-x"]
    axle_count: int
    complete: bool = Field(description="every wheel of every axle has its final verdict")
    missing_wheels: list[str] = Field(description="'<axle>/<side>' still without a verdict")
    pending_wheels: list[str] = Field(default_factory=list,
                                      description="'<axle>/<side>' with an early verdict, polygon pending")
    degraded: list[str] = Field(default_factory=list,
                                description="what was wrong with the data of this passage, in words (the "
                                            "segmenter's record): verdicts rest on what remained")
    observations: list[str] = Field(default_factory=list,
                                    description="facts about the train seen while segmenting, not data faults")
    gratings_not_ok: dict[str, str] = Field(default_factory=dict,
                                            description="sensor id -> status, for every grating not 'ok'")
    wheels: list[ReportWheelRow]

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "passage_id": PID_EXAMPLE, "site": "demo-site", "train_id": "EMU-0420", "t_start_s": 1797149702.12,
        "t_end_s": 1797149717.77, "direction": "+x", "axle_count": 4, "complete": False,
        "missing_wheels": ["4/right"], "pending_wheels": [], "wheels": [{
            "passage_id": PID_EXAMPLE, "site": "demo-site", "train_id": "EMU-0420", "axle_index": 1,
            "side": "left", "rail": "north", "vehicle": "EMU-0420-1", "axle_in_vehicle": 1,
            "speed_kmh": 49.8, "static_load_kN": 71.2, "peak_dynamic_load_kN": 131.0, "dynamic_ratio": 1.84,
            "flat_status": "judged", "flat_detected": True,
            "flat_defects": [{"t_hit_s": 1797149703.83, "depth_mm": 0.21, "length_mm": 39.0, "impact_kN": 131.0,
                              "kind": "fresh"}],
            "flat_max_depth_mm": 0.21, "polygon_status": "judged", "polygon_detected": False,
            "polygon_order": None, "polygon_level_db": None, "detector_tier": "maintenance",
            "alarm": "maintenance", "alarm_state": "open", "damage_score": 3.0, "config_version": "3f2a9c01d4e5"}]}]})


class HistoryPoint(BaseModel):
    passage_id: str
    site: str
    axle_index: int
    t_s: float
    detector_tier: AlarmTier
    tier: AlarmTier
    escalation: str | None
    damage_score: float
    flat_depth_mm: float | None
    polygon_level_db: float | None
    speed_kmh: float
    config_version: str


class Trend(BaseModel):
    passages: int
    damage_score: float | None = Field(description="after the latest passage")
    damage_slope_per_passage: float | None = Field(description="least-squares slope of the score over the last passages")
    flat_depth_slope_mm_per_day: float | None
    polygon_level_slope_db_per_day: float | None
    direction: Literal["worsening", "stable", "improving", "unknown"]


class WheelHistory(BaseModel):
    vehicle: str
    axle_in_vehicle: int
    side: Side
    points: list[HistoryPoint]
    trend: Trend

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "vehicle": "EMU-0420-1", "axle_in_vehicle": 3, "side": "left",
        "points": [{"passage_id": PID_EXAMPLE, "site": "demo-site", "axle_index": 3, "t_s": 1797149703.4,
                    "detector_tier": "watch", "tier": "watch", "escalation": None, "damage_score": 1.0,
                    "flat_depth_mm": 0.06, "polygon_level_db": None, "speed_kmh": 49.8,
                    "config_version": "3f2a9c01d4e5"}],
        "trend": {"passages": 1, "damage_score": 1.0, "damage_slope_per_passage": None,
                  "flat_depth_slope_mm_per_day": None, "polygon_level_slope_db_per_day": None,
                  "direction": "unknown"}}]})


class RecordingOut(BaseModel):
    passage_id: str
    site: str
    path: str
    t_start_s: float
    t_end_s: float
    axle_count: int
    alarms: int
    train_id: str | None
    config_versions: list[str] = Field(description="detector configuration versions that decided this passage")
    download: str = Field(description="URL of the MCAP file")


class ConfigChangeMade(BaseModel):
    site: str
    changed_by: str
    comment: str
    t_s: float = Field(description="when the change was made (Unix s)")


class ConfigVersion(BaseModel):
    config_version: str
    passages: int = Field(description="passages this version decided")
    recordings: int = Field(description="recordings of those passages still indexed")
    first_t_s: float | None = Field(description="first passage it decided (None: none yet)")
    last_t_s: float | None
    first_passage_id: str | None
    last_passage_id: str | None
    changes: list[ConfigChangeMade] = Field(description="changes through the API that put it in force "
                                                        "(empty: a worker's own configuration)")


class ConfigChangeRequest(BaseModel):
    """A new detector configuration for a site, for passages that start after the workers receive it."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{
        "config": {"alarm_policy": {"repeat_offender": {"passages": 3, "steps": 1}}},
        "operator": "J. Doe", "comment": "escalate repeat offenders after three passages"}]})

    config: DetectorConfig = Field(description="pipeline.detect.DetectorConfig as JSON; omitted fields "
                                               "take their defaults")
    operator: str = Field(min_length=1, max_length=200, pattern=r"\S", description="who changes it")
    comment: str = Field(default="", max_length=2000, description="why")


class SiteConfig(BaseModel):
    site: str
    version: str = Field(description="content hash of the configuration")
    config: dict = Field(description="pipeline.detect.DetectorConfig as JSON")
    source: Literal["api", "default"] = Field(
        description="api: the latest change made through the API; default: none was made, the built-in "
                    "defaults (a worker started with its own configuration file runs that instead)")
    changed_by: str | None
    comment: str | None
    t_s: float | None = Field(description="when the change was made (Unix s)")
    published: bool | None = Field(default=None, description="after a change: it was put on the bus at "
                                   "once (false: the API is not connected; workers get it when they query)")


class Problem(BaseModel):
    detail: str = Field(examples=["no passage 'demo-site/1999-01-01T00:00:00.000Z'"])


class Readiness(BaseModel):
    status: Literal["ready", "not ready"]
    problems: list[str] = Field(description="why not ready, in words")
    zenoh: Literal["connected", "disconnected", "not configured"]
    detector_last_heard_s_ago: float | None = Field(description="since the last verdict or recording index")

    model_config = ConfigDict(json_schema_extra={"examples": [
        {"status": "ready", "problems": [], "zenoh": "connected", "detector_last_heard_s_ago": 42.0}]})


class WheelEvidence(BaseModel):
    passage_id: str
    axle_index: int
    side: Side
    rail: Rail
    verdict: dict = Field(description="the wheel's trackside.verdict/1")
    evidence: dict | None = Field(description="trackside.evidence/1 entry: flat hits and limits, polygon "
                                              "spectrum (PI per order and channel, round-wheel reference)")
    strain_around_hits: list[dict] = Field(
        description="per flat hit: t_s, t_rel_ms (n), gratings (ids), strain_ue (n x gratings, microstrain)")

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "passage_id": PID_EXAMPLE, "axle_index": 1, "side": "left", "rail": "north", "verdict": {"alarm": "urgent"},
        "evidence": {"axle_index": 1, "side": "left", "flat": {"hits": [{"t_s": 1797149703.37, "peak_ue": 100.0}]},
                     "polygon_spectrum": {"orders": [1, 2], "layouts": {}}},
        "strain_around_hits": [{"t_s": 1797149703.37, "t_rel_ms": [-0.2, 0.0, 0.2], "gratings": ["NF01"],
                                "strain_ue": [[98.1], [100.0], [98.1]]}]}]})
