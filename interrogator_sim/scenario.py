"""Scenario files (`trackside.scenario/1`): trains, wheel defects, read-out and faults.

:func:`load_scenario` validates a JSON file or dict and raises :class:`ScenarioError`
whose message names the offending field, e.g. ``trains.0.speed_kmh: ...``.

Format (every key but ``schema`` and ``seed`` optional; defaults shown)::

    {"schema": "trackside.scenario/1", "seed": 7,
     "quiet_before_s": 2.0, "quiet_after_s": 2.0,
     "trains": [{
        "consist": "emu8" | "metro6" | "freight4_empty" | "freight4_loaded",
        "vehicles": null,                      # fewer/more vehicles than the consist's
        "speed_kmh": 40,                       # 5..350, or instead:
        "speed_profile": [[0, 40], [8, 0], [20, 0], [30, 30]],   # [t_rel_s, km/h], linear
        "direction": "+x", "gap_before_s": 5.0,
        "train_id": "EMU-0420",                # written to train.json, announced live
        "vehicle_type": null,                  # train.json vehicle_type (alarm-policy rules)
        "wheels": {"3/right": {                # axle from 1 at the front, side in travel direction
            "flats": [{"depth_mm": 0.2, "kind": "fresh" | "rounded", "position_deg": 0,
                       "length_mm": null}],    # length, if given, must match the depth
            "polygon": [{"order": 20, "level_db": 26, "phase_deg": 0}],
            "diameter_m": null, "static_load_kN": null}}}],   # per-wheel overrides
     "endless": null | {"gap_min_s": 20, "gap_max_s": 60, "consists": [...],
                        "speed_min_kmh": 20, "speed_max_kmh": 80,
                        "defective_train_fraction": 0.6,
                        "fleet": null | [{"train_id": "EMU-0417", "consist": "emu8",
                                          "vehicles": null, "vehicle_type": null,
                                          "direction": "+x", "wheels": {...}}],
                        "defect_growth_per_passage": 0.02},
     "readout": {"noise_pm": 0.5, "temperature_offset_pm": 30, "drift_common_pm": 20,
                 "drift_per_grating_pm": 5, "integration_rate_hz": 5000},
     "faults": {"lost_peak_fraction": 0, "dead_sensors": [], "stuck_sensors": [],
                "spikes_per_s": 0, "spike_pm": 50, "dropped_batches_per_min": 0,
                "dropped_batch_s": 0.05, "clock_jitter_s": 0},
     "physics": {"flat_gain": 1.0, "opposite_wheel_fraction": 0.3, "unsprung_mass_kg": null}}

A train enters (its leading axle 6.5 m before the array) ``gap_before_s`` after the previous
train has left the same distance behind it, or after ``quiet_before_s`` for the first.
A flat's ``position_deg`` is the tread angle of its centre from the contact point at the
moment the wheel passes the array middle: 0 deg hits the rail at the array middle.

An endless scenario with a ``fleet`` runs those named trainsets again and again (chosen by
the seed) instead of anonymous random trains, so a site sees the same wheels come back:
each keeps its defects, which grow by ``defect_growth_per_passage`` (flat depth and
polygon amplitude, as a fraction) every time that trainset passes.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from interrogator_sim.consists import CONSISTS
from schemas.validation import describe, read_json_object

SCENARIO_SCHEMA = "trackside.scenario/1"
TRAIN_SCHEMA = "trackside.train/1"
MAX_FLAT_DEPTH_MM = 3.0  # the shallow-flat contact model (d << R) holds up to a few mm
_WHEEL_KEY = re.compile(r"^([1-9][0-9]*)/(left|right)$")


class ScenarioError(ValueError):
    """A scenario that cannot be simulated; the message names the field."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)


def flat_length_mm(depth_mm: float, kind: str, diameter_m: float) -> float:
    """Flat length from depth: fresh d = L^2/(8R), rounded d = L^2/(16R).

    Parameters
    ----------
    depth_mm : float
        Flat depth, mm.
    kind : {"fresh", "rounded"}
    diameter_m : float
        Wheel diameter, m.

    Returns
    -------
    float
        Flat length, mm.
    """
    radius_mm = diameter_m * 500.0
    factor = 8.0 if kind == "fresh" else 16.0
    return math.sqrt(factor * radius_mm * depth_mm)


class FlatSpec(_Model):
    depth_mm: float = Field(gt=0, le=MAX_FLAT_DEPTH_MM)
    kind: Literal["fresh", "rounded"] = "fresh"
    position_deg: float = Field(default=0.0, ge=0, lt=360,
                                description="tread angle of the flat centre from the contact "
                                            "point when the wheel passes the array middle")
    length_mm: float | None = Field(default=None, gt=0,
                                    description="optional; must agree with depth and kind")


class PolygonSpec(_Model):
    order: int = Field(ge=1, le=40)
    level_db: float = Field(ge=-20, le=50, description="RMS radius deviation, dB re 1 um")
    phase_deg: float = Field(default=0.0, ge=0, lt=360)


class WheelSpec(_Model):
    flats: list[FlatSpec] = Field(default_factory=list)
    polygon: list[PolygonSpec] = Field(default_factory=list)
    diameter_m: float | None = Field(default=None, ge=0.6, le=1.3,
                                     description="rolling diameter (worn wheel); default the consist's")
    static_load_kN: float | None = Field(default=None, gt=0, le=250,
                                         description="default the consist's")


class TrainSpec(_Model):
    consist: str
    vehicles: int | None = Field(default=None, ge=1, le=60,
                                 description="number of vehicles (default: the consist's)")
    speed_kmh: float | None = Field(default=None, ge=5, le=350)
    speed_profile: list[tuple[float, float]] | None = Field(
        default=None, min_length=1, description="[[t_rel_s, km/h], ...] from the train's entry")
    direction: Literal["+x", "-x"] = "+x"
    gap_before_s: float = Field(default=5.0, ge=0)
    train_id: str | None = Field(default=None, min_length=1, max_length=100)
    vehicle_type: str | None = Field(default=None, min_length=1, max_length=100)
    wheels: dict[str, WheelSpec] = Field(default_factory=dict)

    @field_validator("consist")
    @classmethod
    def _known_consist(cls, name: str) -> str:
        if name not in CONSISTS:
            raise ValueError(f"unknown consist {name!r}; known: {sorted(CONSISTS)}")
        return name

    @field_validator("speed_profile")
    @classmethod
    def _profile(cls, profile: list[tuple[float, float]] | None):
        if profile is None:
            return profile
        times = [p[0] for p in profile]
        if times[0] != 0:
            raise ValueError("the first point must be at t_rel_s = 0")
        if any(b <= a for a, b in zip(times, times[1:])):
            raise ValueError("t_rel_s must be strictly increasing")
        for i, (_, kmh) in enumerate(profile):
            if not 0 <= kmh <= 350:
                raise ValueError(f"point {i}: speed {kmh} km/h is outside 0..350")
        if profile[-1][1] < 5:
            raise ValueError("the last speed must be >= 5 km/h so the train leaves the array")
        return profile

    @model_validator(mode="after")
    def _speed_and_wheels(self) -> TrainSpec:
        if (self.speed_kmh is None) == (self.speed_profile is None):
            raise ValueError("give exactly one of speed_kmh and speed_profile")
        consist = CONSISTS[self.consist]
        if self.vehicles is not None:
            consist = consist.truncated(self.vehicles)
        n_axles = len(consist.axle_offsets_m())
        for key, wheel in self.wheels.items():
            match = _WHEEL_KEY.match(key)
            if not match:
                raise ValueError(f"wheels: key {key!r} must be '<axle>/<left|right>'")
            if int(match.group(1)) > n_axles:
                raise ValueError(f"wheels.{key}: this train has only {n_axles} axles")
            _check_flats(key, wheel.flats, wheel.diameter_m or consist.wheel_diameter_m)
        return self

    def consist_data(self):
        """The :class:`~interrogator_sim.consists.Consist` of this train."""
        consist = CONSISTS[self.consist]
        return consist if self.vehicles is None else consist.truncated(self.vehicles)

    def train_facts(self) -> dict | None:
        """What a train describer knows of this train (``trackside.train/1``), or None for a
        train without a ``train_id`` (nobody upstream knows it)."""
        if self.train_id is None:
            return None
        consist = self.consist_data()
        facts = {"schema": TRAIN_SCHEMA, "train_id": self.train_id, "wheel_diameter_m": consist.wheel_diameter_m,
                 "axles_per_vehicle": consist.axles_per_vehicle}
        if self.vehicle_type is not None:
            facts["vehicle_type"] = self.vehicle_type
        return facts


def _check_flats(key: str, flats: list[FlatSpec], diameter_m: float) -> None:
    circumference_mm = math.pi * diameter_m * 1000
    arcs = []
    for i, flat in enumerate(flats):
        length = flat_length_mm(flat.depth_mm, flat.kind, diameter_m)
        where = f"wheels.{key}.flats.{i}"
        if flat.length_mm is not None and abs(flat.length_mm - length) > 0.02 * length:
            raise ValueError(f"{where}.length_mm: {flat.length_mm} mm contradicts a {flat.kind} "
                             f"flat of depth {flat.depth_mm} mm on a {diameter_m} m wheel, "
                             f"which is {length:.1f} mm long")
        centre = flat.position_deg / 360 * circumference_mm
        arcs.append((centre - length / 2, centre + length / 2, i))
    arcs.sort()
    # Consecutive flats on the tread, including the pair that wraps around the circumference.
    pairs = list(zip(arcs, arcs[1:]))
    if len(arcs) > 1:
        first = arcs[0]
        pairs.append((arcs[-1], (first[0] + circumference_mm, first[1] + circumference_mm, first[2])))
    for (_, a_end, i), (b_start, _, j) in pairs:
        if b_start < a_end:
            raise ValueError(f"wheels.{key}.flats: flats {i} and {j} overlap on the tread")


class ReadoutSpec(_Model):
    noise_pm: float = Field(default=0.5, ge=0, description="white noise per sample (RMS), pm")
    temperature_offset_pm: float = Field(default=30.0, ge=0,
                                         description="max |offset| of a grating's unloaded reading")
    drift_common_pm: float = Field(default=20.0, ge=0, description="slow common-mode drift amplitude")
    drift_per_grating_pm: float = Field(default=5.0, ge=0)
    integration_rate_hz: float = Field(
        default=5000.0, ge=100, le=100000,
        description="strain is evaluated at this rate (at least once per sample) and averaged "
                    "over each sample interval, like the interrogator's spectrum integration")


class FaultSpec(_Model):
    lost_peak_fraction: float = Field(default=0.0, ge=0, le=1)
    dead_sensors: list[str] = Field(default_factory=list)
    stuck_sensors: list[str] = Field(default_factory=list)
    spikes_per_s: float = Field(default=0.0, ge=0, description="per grating")
    spike_pm: float = Field(default=50.0, ge=0)
    dropped_batches_per_min: float = Field(default=0.0, ge=0)
    dropped_batch_s: float = Field(default=0.05, gt=0, le=1)
    clock_jitter_s: float = Field(default=0.0, ge=0, le=1e-4,
                                  description="RMS jitter of every block's first time stamp")


class PhysicsSpec(_Model):
    flat_gain: float = Field(default=1.0, ge=0, description="scale of flat impact force deviation")
    opposite_wheel_fraction: float = Field(default=0.3, ge=0, le=1,
                                           description="share of a flat's force deviation felt "
                                                       "by the other wheel of the axle")
    unsprung_mass_kg: float | None = Field(default=None, gt=0,
                                           description="per wheel; default from the consist")


class FleetTrainSpec(_Model):
    """A named trainset of an endless scenario's fleet: always the same vehicles and wheels."""

    train_id: str = Field(min_length=1, max_length=100)
    consist: str
    vehicles: int | None = Field(default=None, ge=1, le=60)
    vehicle_type: str | None = Field(default=None, min_length=1, max_length=100)
    direction: Literal["+x", "-x"] = Field(
        default="+x", description="a trainset keeps its direction, so its axle numbers name the same wheels")
    wheels: dict[str, WheelSpec] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _valid_train(self) -> FleetTrainSpec:
        self.as_train(speed_kmh=40.0, gap_before_s=0.0)  # consist and wheel keys checked as for a train
        return self

    @property
    def defective(self) -> bool:
        return any(w.flats or w.polygon for w in self.wheels.values())

    def as_train(self, speed_kmh: float, gap_before_s: float,
                 wheels: dict[str, WheelSpec] | None = None) -> TrainSpec:
        """One passage of this trainset (``wheels``: its wheels as they are by then)."""
        return TrainSpec(consist=self.consist, vehicles=self.vehicles, speed_kmh=speed_kmh,
                         direction=self.direction, gap_before_s=gap_before_s, train_id=self.train_id,
                         vehicle_type=self.vehicle_type, wheels=self.wheels if wheels is None else wheels)


class EndlessSpec(_Model):
    gap_min_s: float = Field(default=20.0, ge=0)
    gap_max_s: float = Field(default=60.0, ge=0)
    consists: list[str] = Field(default_factory=lambda: ["emu8", "metro6", "freight4_loaded",
                                                         "freight4_empty"], min_length=1)
    speed_min_kmh: float = Field(default=20.0, ge=5, le=350)
    speed_max_kmh: float = Field(default=80.0, ge=5, le=350)
    defective_train_fraction: float = Field(default=0.6, ge=0, le=1)
    first_train_gap_s: float | None = Field(
        default=None, ge=0, description="gap before the first train (default: drawn like the others); "
                                        "the demo sets a short one so a new user sees a train at once")
    first_train_defective: bool = Field(default=False, description="the first train always has a defect")
    fleet: list[FleetTrainSpec] | None = Field(
        default=None, min_length=1, description="named trainsets that come back (consists and "
                                                "defective_train_fraction are then not used)")
    defect_growth_per_passage: float = Field(
        default=0.0, ge=0, le=0.2, description="fleet: growth of flat depth and polygon amplitude per "
                                               "passage of the trainset, as a fraction")

    @model_validator(mode="after")
    def _ranges(self) -> EndlessSpec:
        if self.gap_max_s < self.gap_min_s:
            raise ValueError("gap_max_s must be >= gap_min_s")
        if self.speed_max_kmh < self.speed_min_kmh:
            raise ValueError("speed_max_kmh must be >= speed_min_kmh")
        for i, name in enumerate(self.consists):
            if name not in CONSISTS:
                raise ValueError(f"consists.{i}: unknown consist {name!r}; known: {sorted(CONSISTS)}")
        ids = [t.train_id for t in self.fleet or []]
        if len(set(ids)) != len(ids):
            raise ValueError(f"fleet: train_id must be unique, got {ids}")
        if self.first_train_defective and self.fleet and not any(t.defective for t in self.fleet):
            raise ValueError("first_train_defective: no trainset of the fleet has a defective wheel")
        return self


class Scenario(_Model):
    schema_: Literal["trackside.scenario/1"] = Field(alias="schema")
    seed: int = Field(ge=0)
    quiet_before_s: float = Field(default=2.0, ge=0)
    quiet_after_s: float = Field(default=2.0, ge=0)
    trains: list[TrainSpec] = Field(default_factory=list)
    endless: EndlessSpec | None = None
    readout: ReadoutSpec = Field(default_factory=ReadoutSpec)
    faults: FaultSpec = Field(default_factory=FaultSpec)
    physics: PhysicsSpec = Field(default_factory=PhysicsSpec)

    @model_validator(mode="after")
    def _trains_or_endless(self) -> Scenario:
        if self.endless is not None and self.trains:
            raise ValueError("give either trains or endless, not both")
        return self


def load_scenario(path_or_dict: str | Path | dict) -> Scenario:
    """Read and validate a scenario.

    Parameters
    ----------
    path_or_dict : str, Path or dict
        A ``trackside.scenario/1`` JSON file, or its already-parsed content.

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError
        When the file is missing or unreadable, or a field is invalid (named in the message).
    """
    if isinstance(path_or_dict, dict):
        data, source = path_or_dict, "scenario"
    else:
        data, source = read_json_object(Path(path_or_dict), ScenarioError), str(path_or_dict)
    try:
        return Scenario.model_validate(data)
    except ValidationError as err:
        raise ScenarioError(describe(source, err)) from None
