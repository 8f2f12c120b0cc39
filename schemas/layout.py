"""Sensor layout: the `trackside.layout/1` file of the interchange contract.

The layout is data. Every service and the offline tools load it through
:func:`load_layout`, which validates it and names the offending field when it
is wrong.  Column order of a sampling group on the wire and in MCAP is the
order of that group's sensors in the layout file.
"""

from __future__ import annotations

import json
import zlib
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, model_validator

from schemas.validation import describe, read_json_object

LAYOUT_SCHEMA = "trackside.layout/1"

Rail = Literal["north", "south"]
Mount = Literal["foot", "web_rosette", "web_vertical"]
Face = Literal["field", "gauge"]


class LayoutError(ValueError):
    """A layout file that cannot be used; the message names file and field."""


class SamplingGroup(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)

    name: str = Field(min_length=1, pattern=r"^[a-z0-9_]+$")
    rate_hz: float = Field(gt=0)


class Sensor(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)

    id: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_.-]+$")
    group: str
    rail: Rail
    mount: Mount
    x_m: float
    lambda0_nm: float = Field(gt=1000, lt=2000)
    k_pm_per_ue: float = Field(default=1.0, gt=0)
    angle_deg: Literal[45, -45] | None = None
    face: Face | None = None
    faulty: bool = False

    @model_validator(mode="after")
    def _mount_fields(self) -> Sensor:
        if self.mount == "web_rosette" and (self.angle_deg is None or self.face is None):
            raise ValueError("a web_rosette sensor needs angle_deg (45 or -45) and face")
        if self.mount == "web_vertical" and self.face is None:
            raise ValueError("a web_vertical sensor needs face (field or gauge)")
        return self


class Layout(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True, populate_by_name=True)

    schema_: Literal["trackside.layout/1"] = Field(alias="schema")
    site: str = Field(min_length=1, pattern=r"^[a-z0-9][a-z0-9_-]*$")
    sleepers_x_m: list[float] = Field(min_length=2)
    left_rail_facing_plus_x: Rail
    groups: list[SamplingGroup] = Field(min_length=1)
    sensors: list[Sensor] = Field(min_length=1)
    _layout_id: int | None = PrivateAttr(default=None)

    @model_validator(mode="after")
    def _consistent(self) -> Layout:
        if any(b <= a for a, b in zip(self.sleepers_x_m, self.sleepers_x_m[1:])):
            raise ValueError("sleepers_x_m must be strictly increasing")
        names = [g.name for g in self.groups]
        if len(set(names)) != len(names):
            raise ValueError(f"groups: duplicate group name in {names}")
        ids = [s.id for s in self.sensors]
        dupes = sorted({i for i in ids if ids.count(i) > 1})
        if dupes:
            raise ValueError(f"sensors: duplicate id {dupes[0]!r}")
        for i, s in enumerate(self.sensors):
            if s.group not in names:
                raise ValueError(f"sensors.{i}.group: {s.group!r} is not one of the groups {names}")
        return self

    # -- lookups ---------------------------------------------------------------------------
    def group(self, name: str) -> SamplingGroup:
        for g in self.groups:
            if g.name == name:
                return g
        raise KeyError(f"layout of site {self.site!r} has no group {name!r}")

    def sensors_in(self, group: str) -> list[Sensor]:
        """Sensors of one group, in column order."""
        return [s for s in self.sensors if s.group == group]

    def rail_side(self, rail: Rail, direction: Literal["+x", "-x"]) -> Literal["left", "right"]:
        """Side of the train (in its travel direction) that runs on ``rail``."""
        left_plus = self.left_rail_facing_plus_x
        on_left = (rail == left_plus) == (direction == "+x")
        return "left" if on_left else "right"

    def side_rail(self, side: Literal["left", "right"], direction: Literal["+x", "-x"]) -> Rail:
        for rail in ("north", "south"):
            if self.rail_side(rail, direction) == side:
                return rail
        raise AssertionError("unreachable")

    def layout_id(self) -> int:
        """CRC-32 of the canonical JSON: frames and windows carry it so a worker can
        refuse data made against another layout version."""
        if self._layout_id is None:
            self._layout_id = zlib.crc32(self.canonical_json().encode())
        return self._layout_id

    def canonical_json(self) -> str:
        return json.dumps(self.model_dump(by_alias=True, mode="json"), sort_keys=True,
                          separators=(",", ":"))


def parse_layout(data: dict, source: str = "layout") -> Layout:
    try:
        return Layout.model_validate(data)
    except ValidationError as err:
        raise LayoutError(describe(source, err)) from None


def load_layout(path: str | Path) -> Layout:
    """Read and validate a ``layout.json``; raise :class:`LayoutError` naming the field."""
    return parse_layout(read_json_object(Path(path), LayoutError), str(path))


DEFAULT_LAYOUT_PATH = Path(__file__).with_name("data") / "layout.json"


def default_layout() -> Layout:
    """The thesis's 66-FBG hybrid layout shipped with the package."""
    return load_layout(DEFAULT_LAYOUT_PATH)


def hybrid_layout(site: str = "demo-site") -> dict:
    """Build the thesis's 66-FBG hybrid layout (chapters 3, 4, 6) as interchange JSON.

    Per rail: 21 foot FBGs at 0.15 m over 3 m (every 4th above a sleeper), and in the
    sleeper bay [1.2, 1.8] m two shear sections (0.15 m and 0.45 m into the bay) of four
    +-45 deg rosette gratings on both web faces, plus two vertical gratings (both faces)
    above each of the bay's sleepers.  Gratings on one fibre are 1.8 nm (foot) and 2.5 nm
    (web) apart, so +-300 microstrain never makes two peaks cross.
    """
    sensors: list[dict] = []
    bay = (1.2, 1.8)
    for rail, tag in (("north", "N"), ("south", "S")):
        for i in range(21):
            sensors.append({"id": f"{tag}F{i + 1:02d}", "group": "foot", "rail": rail,
                            "mount": "foot", "x_m": round(0.15 * i, 3),
                            "lambda0_nm": round(1527.0 + 1.8 * i, 3), "k_pm_per_ue": 1.0})
        web = []
        for section_x in (bay[0] + 0.15, bay[0] + 0.45):
            for face in ("field", "gauge"):
                for angle in (45, -45):
                    web.append({"mount": "web_rosette", "x_m": round(section_x, 3),
                                "angle_deg": angle, "face": face})
        for sleeper_x in bay:
            for face in ("field", "gauge"):
                web.append({"mount": "web_vertical", "x_m": sleeper_x, "face": face})
        n_rosette = 0
        n_vertical = 0
        for j, w in enumerate(web):
            if w["mount"] == "web_rosette":
                n_rosette += 1
                sid = f"{tag}WO{n_rosette}"
            else:
                n_vertical += 1
                sid = f"{tag}WV{n_vertical}"
            sensors.append({"id": sid, "group": "web", "rail": rail, **w,
                            "lambda0_nm": round(1530.0 + 2.5 * j, 3), "k_pm_per_ue": 1.0})
    return {
        "schema": LAYOUT_SCHEMA,
        "site": site,
        "sleepers_x_m": [round(0.6 * k, 3) for k in range(6)],
        "left_rail_facing_plus_x": "north",
        "groups": [{"name": "foot", "rate_hz": 5000}, {"name": "web", "rate_hz": 1000}],
        "sensors": sensors,
    }
