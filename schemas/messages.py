"""Messages between the services, and the interchange report (`trackside.report/1`).

Segmentation publishes a :class:`PassageRecord` when a train has left and one
:class:`WheelWindow` per wheel; detectors publish one :class:`WheelVerdict` per wheel and
an :class:`Alarm` for every wheel whose alarm tier is not ``none``.  All JSON models
carry their ``schema`` name and version so a reader can refuse what it does not know.

Conventions (from the interchange contract): axles are numbered from 1 at the leading
axle in the direction of travel; ``side`` is ``left``/``right`` in the direction of
travel; times are seconds on the recording's clock (``t_s``), which for live data is
seconds since the Unix epoch.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

Side = Literal["left", "right"]
Rail = Literal["north", "south"]
Direction = Literal["+x", "-x"]
AlarmTier = Literal["none", "watch", "maintenance", "urgent"]
ALARM_TIERS: tuple[AlarmTier, ...] = ("none", "watch", "maintenance", "urgent")

PASSAGE_SCHEMA = "trackside.passage/1"
WINDOW_SCHEMA = "trackside.window/1"
VERDICT_SCHEMA = "trackside.verdict/1"
ALARM_SCHEMA = "trackside.alarm/1"
PROGRESS_SCHEMA = "trackside.passage_progress/1"
ANNOUNCEMENT_SCHEMA = "trackside.train_announcement/1"
CONFIG_CHANGE_SCHEMA = "trackside.config_change/1"
REPORT_SCHEMA = "trackside.report/1"


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", populate_by_name=True)


# --------------------------------------------------------------------------- passages
PASSAGE_START_SCHEMA = "trackside.passage_start/1"


class PassageStarted(_Model):
    """A train has entered the array: recorders open a file, detectors reset per-passage state."""

    schema_: Literal["trackside.passage_start/1"] = Field(default=PASSAGE_START_SCHEMA, alias="schema")
    passage_id: str
    site: str
    layout_id: int
    t_start_s: float = Field(description="start of the passage including the pre-trigger margin")
    train: dict | None = Field(default=None, description="the trackside.train/1 facts the segmenter used "
                                                         "(None: vehicles inferred from axle spacing)")


class AxleRecord(_Model):
    index: int = Field(ge=1, description="1 = leading axle in the direction of travel")
    t_s: float = Field(description="time the axle passes the middle of the instrumented section")
    speed_kmh: float
    vehicle: int | None = Field(default=None, ge=1, description="vehicle number from the front, when grouped")
    axle_in_vehicle: int | None = Field(default=None, ge=1)


class SensorHealth(_Model):
    sensor_id: str
    status: Literal["ok", "dead", "stuck", "noisy", "excluded"]
    lost_fraction: float = Field(ge=0, le=1)


class PassageRecord(_Model):
    schema_: Literal["trackside.passage/1"] = Field(default=PASSAGE_SCHEMA, alias="schema")
    passage_id: str = Field(description="'<site>/<UTC ISO time of the passage start>'")
    site: str
    layout_id: int
    t_start_s: float
    t_end_s: float
    direction: Direction
    axle_count: int = Field(ge=0)
    axles: list[AxleRecord]
    acceleration_mps2: float = 0.0
    train_id: str | None = None
    degraded: list[str] = Field(default_factory=list, description="what went wrong, in words")
    observations: list[str] = Field(
        default_factory=list, description="facts about the train seen while segmenting that are not faults of "
                                          "the data, in words (a wheel losing rail contact, for example)")
    sensor_health: list[SensorHealth] = Field(default_factory=list)
    clock: dict[str, tuple[int, float]] | None = Field(
        default=None, description="each sampling group's sample clock at the passage start: the (sample index, "
                                  "time s) it counts from, so a replay of the recording keeps the live "
                                  "segmenter's time base bit for bit")


class PassageProgress(_Model):
    """While a train is on the array: what the segmenter already knows for certain.

    Every axle whose middle-of-array time is at or before ``t_known_s`` is among the first
    ``axles_published`` axles, whose windows have all been published.  A detector may
    judge a wheel as soon as every axle that can influence it is known, long before the
    train has left.  Emitted at fixed stream-time steps, so a replay reproduces them.
    """

    schema_: Literal["trackside.passage_progress/1"] = Field(default=PROGRESS_SCHEMA, alias="schema")
    passage_id: str
    site: str
    layout_id: int
    t_known_s: float
    axles_published: int = Field(ge=0)
    direction: Direction | None = Field(default=None, description="None until the first axle is seen")
    sensor_health: list[SensorHealth] = Field(
        default_factory=list, description="gratings judged unusable so far (status != ok)")


class TrainAnnouncement(_Model):
    """A train describer's (or RFID reader's) notice that a known train is approaching.

    ``train`` is the interchange ``trackside.train/1`` object; detectors match it to the
    passage that starts within ``tolerance_s`` of ``t_expected_s``.
    """

    schema_: Literal["trackside.train_announcement/1"] = Field(default=ANNOUNCEMENT_SCHEMA,
                                                               alias="schema")
    site: str
    t_expected_s: float = Field(description="when the train's head is expected at the array (s)")
    tolerance_s: float = Field(default=30.0, gt=0)
    train: dict


class ConfigChange(_Model):
    """A new detector configuration for a site, in force for passages that start after it.

    ``config`` is a ``pipeline.detect.DetectorConfig`` as JSON; ``version`` its content hash.
    """

    schema_: Literal["trackside.config_change/1"] = Field(default=CONFIG_CHANGE_SCHEMA, alias="schema")
    site: str
    version: str
    config: dict
    changed_by: str
    comment: str = ""
    t_s: float = Field(description="when the change was made (Unix s)")


# --------------------------------------------------------------------------- windows
class GroupWindowHeader(_Model):
    group: str
    rate_hz: float
    first_sample_index: int
    t0_s: float
    sensor_ids: list[str]
    frame_count: int


class WindowHeader(_Model):
    schema_: Literal["trackside.window/1"] = Field(default=WINDOW_SCHEMA, alias="schema")
    passage_id: str
    site: str
    layout_id: int
    axle_index: int = Field(ge=1)
    side: Side
    rail: Rail
    direction: Direction
    t_center_s: float
    speed_kmh: float
    wheel_diameter_m: float | None = None
    groups: list[GroupWindowHeader]


@dataclass(frozen=True, eq=False)
class WheelWindow:
    """Strain (microstrain, unloaded baseline removed) of every grating of one wheel's rail
    around the time that wheel crosses the array; one array per sampling group, of shape
    (frame_count, len(sensor_ids)); NaN where a peak was lost."""

    header: WindowHeader
    strain_ue: dict[str, np.ndarray]

    def encode(self) -> bytes:
        head = self.header.model_dump_json(by_alias=True).encode()
        parts = [struct.pack("<4sI", b"TSWW", len(head)), head]
        for g in self.header.groups:
            arr = np.ascontiguousarray(self.strain_ue[g.group], dtype="<f8")
            if arr.shape != (g.frame_count, len(g.sensor_ids)):
                raise ValueError(f"window array {g.group} has shape {arr.shape}, header says "
                                 f"{(g.frame_count, len(g.sensor_ids))}")
            parts.append(arr.tobytes())
        return b"".join(parts)

    @classmethod
    def decode(cls, payload: bytes) -> WheelWindow:
        if len(payload) < 8 or payload[:4] != b"TSWW":
            raise ValueError("not a trackside.window/1 payload (bad magic)")
        (head_len,) = struct.unpack_from("<I", payload, 4)
        if 8 + head_len > len(payload):
            raise ValueError("window header runs past the end of the payload")
        header = WindowHeader.model_validate_json(payload[8:8 + head_len])
        offset = 8 + head_len
        arrays: dict[str, np.ndarray] = {}
        for g in header.groups:
            n = g.frame_count * len(g.sensor_ids)
            if offset + 8 * n > len(payload):
                raise ValueError(f"window payload too short for group {g.group}")
            arrays[g.group] = np.frombuffer(payload, "<f8", count=n, offset=offset).reshape(
                g.frame_count, len(g.sensor_ids))
            offset += 8 * n
        if offset != len(payload):
            raise ValueError(f"window payload has {len(payload) - offset} trailing bytes")
        return cls(header=header, strain_ue=arrays)


# --------------------------------------------------------------------------- verdicts
class FlatDefect(_Model):
    t_hit_s: float
    depth_mm: float | None = None
    length_mm: float | None = None
    impact_kN: float | None = None
    tread_position_deg: float | None = None
    gratings: list[str] = Field(default_factory=list, description="gratings that confirmed the hit")
    kind: Literal["fresh", "rounded"] | None = Field(
        default=None, description="fresh (an edged chord, just formed) or rounded (worn smooth) as the "
                                  "impact pulse's shape tells; None where not told")


class FlatResult(_Model):
    status: Literal["judged", "insufficient_data"] = "judged"
    detected: bool
    defects: list[FlatDefect] = Field(default_factory=list)
    gratings_used: list[str] = Field(default_factory=list)
    reason: str | None = None


class PolygonResult(_Model):
    status: Literal["judged", "insufficient_data", "pending"] = Field(
        default="judged", description="pending: the flat verdict is out early, the polygon "
                                      "verdict follows when the train has left")
    detected: bool
    order: int | None = None
    level_db: float | None = None
    diameter_source: Literal["train.json", "consist_default", "nominal"] | None = None
    reason: str | None = None


class WheelVerdict(_Model):
    schema_: Literal["trackside.verdict/1"] = Field(default=VERDICT_SCHEMA, alias="schema")
    passage_id: str
    site: str
    axle_index: int
    side: Side
    rail: Rail
    t_s: float
    speed_kmh: float
    static_load_kN: float | None = None
    peak_dynamic_load_kN: float | None = None
    dynamic_ratio: float | None = None
    flat: FlatResult
    polygon: PolygonResult
    alarm: AlarmTier
    software_version: str
    config_version: str


class Alarm(_Model):
    schema_: Literal["trackside.alarm/1"] = Field(default=ALARM_SCHEMA, alias="schema")
    alarm_id: str = Field(description="'<passage_id>/<axle>/<side>'")
    passage_id: str
    site: str
    axle_index: int
    side: Side
    tier: AlarmTier
    t_s: float
    reason: str


def alarm_id(passage_id: str, axle_index: int, side: str) -> str:
    return f"{passage_id}/{axle_index}/{side}"


# --------------------------------------------------------------------------- report
class ReportFlat(_Model):
    detected: bool
    defects: list[dict]


class ReportPolygon(_Model):
    detected: bool
    order: int | None
    level_db: float | None


class ReportWheel(_Model):
    model_config = ConfigDict(extra="allow")
    side: Side
    rail: Rail
    flat: ReportFlat
    polygon: ReportPolygon
    alarm: AlarmTier


class ReportAxle(_Model):
    model_config = ConfigDict(extra="allow")
    index: int = Field(ge=1)
    t_s: float
    speed_kmh: float
    wheels: list[ReportWheel] = Field(min_length=2, max_length=2)


class ReportPassage(_Model):
    model_config = ConfigDict(extra="allow")
    passage_id: str
    t_start_s: float
    t_end_s: float
    direction: Direction
    axle_count: int
    axles: list[ReportAxle]


class Report(_Model):
    """`trackside.report/1`; validated exactly as the interchange contract writes it."""

    model_config = ConfigDict(extra="allow", populate_by_name=True)
    schema_: Literal["trackside.report/1"] = Field(default=REPORT_SCHEMA, alias="schema")
    software_version: str
    passages: list[ReportPassage]


def build_report(passages: list[PassageRecord], verdicts: list[WheelVerdict],
                 software_version: str) -> Report:
    """Assemble the interchange report from passage records and their wheel verdicts.

    A trigger that found no axle (``axle_count == 0``) is not a train and is left out."""
    by_wheel = {(v.passage_id, v.axle_index, v.side): v for v in verdicts}
    out = []
    for p in passages:
        if p.axle_count == 0:
            continue
        axles = []
        for a in p.axles:
            wheels = []
            for side in ("left", "right"):
                v = by_wheel.get((p.passage_id, a.index, side))
                if v is None:
                    raise ValueError(f"no verdict for {p.passage_id} axle {a.index} {side}")
                defects = [{"t_hit_s": d.t_hit_s, "depth_mm": d.depth_mm, "length_mm": d.length_mm,
                            "impact_kN": d.impact_kN} for d in v.flat.defects]
                wheels.append(ReportWheel(
                    side=side, rail=v.rail,
                    flat=ReportFlat(detected=v.flat.detected, defects=defects),
                    polygon=ReportPolygon(detected=v.polygon.detected, order=v.polygon.order,
                                          level_db=v.polygon.level_db),
                    alarm=v.alarm,
                    flat_status=v.flat.status, polygon_status=v.polygon.status,
                    static_load_kN=v.static_load_kN, dynamic_ratio=v.dynamic_ratio))
            axles.append(ReportAxle(index=a.index, t_s=a.t_s, speed_kmh=a.speed_kmh, wheels=wheels))
        out.append(ReportPassage(passage_id=p.passage_id, t_start_s=p.t_start_s, t_end_s=p.t_end_s,
                                 direction=p.direction, axle_count=p.axle_count, axles=axles))
    return Report(software_version=software_version, passages=out)


def dumps(model: BaseModel) -> bytes:
    return model.model_dump_json(by_alias=True).encode()


def report_json(report: Report) -> str:
    return json.dumps(report.model_dump(by_alias=True, mode="json"), indent=2)
