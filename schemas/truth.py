"""Simulator ground truth for one train passage (`trackside.truth/1`).

The simulator knows what it put on every wheel; it publishes one :class:`PassageTruth`
per train so audits and benchmarks can score the detectors against it.  Conventions are
those of the report: axles from 1 at the leading axle in the direction of travel, ``side``
left/right in the direction of travel, times in seconds on the recording's clock.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

TRUTH_SCHEMA = "trackside.truth/1"


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", populate_by_name=True, serialize_by_alias=True)


class FlatHit(_Model):
    """One impact of a flat on the rail (only hits near enough to the array to be seen)."""

    t_s: float = Field(description="time the flat's centre meets the rail")
    x_m: float = Field(description="rail position of the hit, layout axis")
    peak_force_kN: float = Field(description="largest wheel-rail force during the hit")
    min_force_kN: float = Field(description="smallest wheel-rail force during the hit")
    contact_loss: bool = Field(description="the wheel left the rail during the hit")
    seen_by: list[str] = Field(default_factory=list,
                               description="gratings whose strain change from this hit exceeds "
                                           "3x the read-out noise, layout order")


class FlatTruth(_Model):
    kind: Literal["fresh", "rounded"]
    depth_mm: float
    length_mm: float
    depth_relation: Literal["L^2/(8R)", "L^2/(16R)"]
    position_deg: float = Field(description="tread angle of the flat centre from the contact "
                                            "point when the wheel passes the array middle")
    hits: list[FlatHit]


class PolygonTruth(_Model):
    order: int = Field(ge=1, le=40)
    level_db: float = Field(description="RMS radius deviation in dB re 1 um")
    phase_deg: float


class WheelTruth(_Model):
    side: Literal["left", "right"]
    rail: Literal["north", "south"]
    static_load_kN: float
    diameter_m: float
    flats: list[FlatTruth] = Field(default_factory=list)
    polygon: list[PolygonTruth] = Field(default_factory=list)
    defective: bool


class AxleTruth(_Model):
    index: int = Field(ge=1, description="1 = leading axle in the direction of travel")
    t_s: float = Field(description="time the axle passes the middle of the array")
    speed_kmh: float = Field(description="speed at that time")
    wheels: list[WheelTruth]


class PassageTruth(_Model):
    schema_: Literal["trackside.truth/1"] = Field(default=TRUTH_SCHEMA, alias="schema")
    train_index: int = Field(ge=0, description="index of the train in the scenario")
    consist: str
    train_id: str | None = None
    direction: Literal["+x", "-x"]
    t_first_axle_s: float
    t_last_axle_s: float
    axles: list[AxleTruth]
