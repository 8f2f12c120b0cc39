"""Alarm policy: from a wheel's measured condition to a tier ``none``/``watch``/``maintenance``/``urgent``.

Thresholds are versioned configuration.  Every value carries its source and whether that
source was verified, so a controller can see why a wheel was called urgent and how much
the number can be trusted.

Three layers:

- :func:`wheel_tier`: one wheel on one passage (run by the detector, ``pipeline/detect.py``);
- :meth:`AlarmPolicy.for_context`: per-site and per-vehicle-type overrides of thresholds
  (``rules``), giving the policy that applies to one passage;
- :func:`escalate` and :func:`damage_score`: what needs the wheel's history across
  passages (repeat-offender escalation and a per-wheel damage score).  The detector sees one
  passage only, so the API's store applies these when it ingests verdicts.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from schemas.messages import ALARM_TIERS, AlarmTier, FlatResult, PolygonResult

KIP_KN = 4.448222

THRESHOLD_NAMES = ("flat_depth_urgent", "flat_depth_maintenance", "impact_urgent", "impact_maintenance",
                   "polygon_level_maintenance", "polygon_level_watch")


# (lower tier, higher tier) pairs of thresholds of one quantity.
_TIER_ORDER = (("flat_depth_maintenance", "flat_depth_urgent"), ("impact_maintenance", "impact_urgent"),
               ("polygon_level_watch", "polygon_level_maintenance"))


def _check_sizes(thresholds: dict[str, Threshold]) -> None:
    """Flat depths and impact forces are sizes: a threshold at or below zero alarms every wheel."""
    for name, t in thresholds.items():
        if not name.startswith("polygon") and t.value <= 0:
            raise ValueError(f"{name} must be positive ({t.unit}), got {t.value:g}")


class Threshold(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    value: float = Field(allow_inf_nan=False)
    unit: str
    source: str
    status: Literal["verified", "unverified", "site_choice"]


class PolicyRule(BaseModel):
    """Threshold overrides for one site and/or one vehicle type (``None`` matches any)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(description="shown in reasons, e.g. 'freight on the mainline site'")
    site: str | None = None
    vehicle_type: str | None = Field(default=None, description="as named by train.json `vehicle_type`")
    thresholds: dict[str, Threshold] = Field(description="threshold name -> replacement value")

    @model_validator(mode="after")
    def _known_thresholds(self) -> PolicyRule:
        _check_sizes(self.thresholds)
        unknown = sorted(set(self.thresholds) - set(THRESHOLD_NAMES))
        if unknown:
            raise ValueError(f"rule {self.name!r}: unknown threshold(s) {unknown}; "
                             f"known: {list(THRESHOLD_NAMES)}")
        return self

    def matches(self, site: str | None, vehicle_type: str | None) -> bool:
        return ((self.site is None or self.site == site)
                and (self.vehicle_type is None or self.vehicle_type == vehicle_type))


class RepeatOffender(BaseModel):
    """Escalation of a wheel that alarms on several consecutive passages."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    passages: int = Field(default=3, ge=2, description="consecutive alarming passages, this one included")
    steps: int = Field(default=1, ge=1, le=3, description="tiers to raise by, capped at urgent")
    source: str = "site choice: a defect confirmed on three trains in a row is not a false alarm"
    status: Literal["verified", "unverified", "site_choice"] = "site_choice"


class DamageScore(BaseModel):
    """Per-wheel damage score: ``score_n = decay * score_(n-1) + weight[tier_n]`` over passages."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    decay: float = Field(default=0.8, gt=0, lt=1, description="per passage")
    weights: dict[AlarmTier, float] = Field(
        default_factory=lambda: {"none": 0.0, "watch": 1.0, "maintenance": 3.0, "urgent": 9.0})
    source: str = "site choice: geometric tier weights, memory of about five passages"
    status: Literal["verified", "unverified", "site_choice"] = "site_choice"

    @model_validator(mode="after")
    def _every_tier(self) -> DamageScore:
        missing = [t for t in ALARM_TIERS if t not in self.weights]
        if missing:
            raise ValueError(f"damage score weights missing for tier(s) {missing}")
        return self


class AlarmPolicy(BaseModel):
    """Tier thresholds; the highest tier whose condition holds wins."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    version: str = "2026-12-13.2"
    flat_depth_urgent: Threshold = Threshold(
        value=0.25, unit="mm", status="unverified",
        source="thesis l.7689-7691 citing CRC 2013: HSR radius-deviation limit 0.25-0.3 mm (lower bound)")
    flat_depth_maintenance: Threshold = Threshold(
        value=0.1, unit="mm", status="site_choice",
        source="site choice: plan re-profiling well before the 0.25 mm limit")
    impact_urgent: Threshold = Threshold(
        value=90 * KIP_KN, unit="kN", status="verified",
        source="FRA Safety Advisory 2023-04: replace wheels above 90 kips wherever found")
    impact_maintenance: Threshold = Threshold(
        value=80 * KIP_KN, unit="kN", status="verified",
        source="FRA Safety Advisory 2023-04: replace wheels above 80 kips when in a repair shop")
    polygon_level_maintenance: Threshold = Threshold(
        value=26.0, unit="dB re 1 um", status="unverified",
        source="thesis abstract: 26 dB (0.05 mm) polygon found on all layouts; plan re-profiling")
    polygon_level_watch: Threshold = Threshold(
        value=18.0, unit="dB re 1 um", status="unverified",
        source="thesis l.1353-1358: orders 15-25 below 20 dB already cause bogie faults; "
               "a detected polygon is watched whatever its level, this value is for displays")
    any_flat_tier: AlarmTier = Field(
        default="watch", description="tier of a confirmed flat whose size could not be estimated")
    rules: tuple[PolicyRule, ...] = Field(
        default=(), description="per-site / per-vehicle-type overrides, applied in order (later wins)")
    repeat_offender: RepeatOffender = Field(default_factory=RepeatOffender)
    damage: DamageScore = Field(default_factory=DamageScore)

    @model_validator(mode="after")
    def _ordered_tiers(self) -> AlarmPolicy:
        _check_sizes({name: getattr(self, name) for name in THRESHOLD_NAMES})
        for lower, upper in _TIER_ORDER:
            if getattr(self, lower).value > getattr(self, upper).value:
                raise ValueError(f"{lower} ({getattr(self, lower).value:g}) is above {upper} "
                                 f"({getattr(self, upper).value:g}): the lower tier must trigger first")
        return self

    def for_context(self, site: str | None, vehicle_type: str | None = None) -> AlarmPolicy:
        """The policy for one passage: every matching rule's thresholds replace the defaults."""
        overrides: dict[str, Threshold] = {}
        for rule in self.rules:
            if rule.matches(site, vehicle_type):
                overrides.update(rule.thresholds)
        return self.model_copy(update=overrides) if overrides else self


def _max_tier(*tiers: AlarmTier) -> AlarmTier:
    return max(tiers, key=ALARM_TIERS.index)


def wheel_tier(flat: FlatResult, polygon: PolygonResult, policy: AlarmPolicy) -> tuple[AlarmTier, str]:
    """Tier of one wheel and the reason in words."""
    tier: AlarmTier = "none"
    reasons: list[str] = []
    if flat.detected:
        for d in flat.defects:
            t: AlarmTier = policy.any_flat_tier
            if d.depth_mm is not None and d.depth_mm >= policy.flat_depth_urgent.value:
                t = "urgent"
            elif d.impact_kN is not None and d.impact_kN >= policy.impact_urgent.value:
                t = "urgent"
            elif d.depth_mm is not None and d.depth_mm >= policy.flat_depth_maintenance.value:
                t = "maintenance"
            elif d.impact_kN is not None and d.impact_kN >= policy.impact_maintenance.value:
                t = "maintenance"
            tier = _max_tier(tier, t)
        sizes = ", ".join(f"{d.depth_mm:.2f} mm" if d.depth_mm is not None else "size unknown"
                          for d in flat.defects)
        reasons.append(f"flat ({len(flat.defects)} defect(s): {sizes})")
    if polygon.detected:
        t = "watch"
        if polygon.level_db is not None and polygon.level_db >= policy.polygon_level_maintenance.value:
            t = "maintenance"
        tier = _max_tier(tier, t)
        level = f"{polygon.level_db:.1f} dB" if polygon.level_db is not None else "level unknown"
        reasons.append(f"polygon order {polygon.order} at {level}")
    return tier, "; ".join(reasons) or "no defect found"


def escalate(tier: AlarmTier, earlier_tiers: list[AlarmTier], policy: AlarmPolicy) -> tuple[AlarmTier, str | None]:
    """Repeat-offender escalation of one wheel's tier on this passage.

    Parameters
    ----------
    tier : the detector's tier for this passage.
    earlier_tiers : the same wheel's detector tiers on its earlier passages, newest first.
    policy : gives ``repeat_offender.passages`` and ``.steps``.

    Returns
    -------
    (tier, reason): the raised tier and why, or the tier unchanged and ``None``.
    """
    rule = policy.repeat_offender
    needed = rule.passages - 1
    if tier == "none" or len(earlier_tiers) < needed or "none" in earlier_tiers[:needed]:
        return tier, None
    raised = ALARM_TIERS[min(ALARM_TIERS.index(tier) + rule.steps, len(ALARM_TIERS) - 1)]
    if raised == tier:
        return tier, None
    return raised, f"repeat offender: alarmed on {rule.passages} consecutive passages, {tier} raised to {raised}"


def damage_score(previous_score: float, tier: AlarmTier, policy: AlarmPolicy) -> float:
    """Damage score of a wheel after one more passage (dimensionless, >= 0).

    ``previous_score`` is the score after the wheel's previous passage (0 for its first).
    """
    return policy.damage.decay * previous_score + policy.damage.weights[tier]
