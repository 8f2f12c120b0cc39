"""Alarm policy: from a wheel's measured condition to a tier ``none``/``watch``/``maintenance``/``urgent``.

Thresholds are versioned configuration.  Every value carries its source and whether that
source was verified, so a controller can see why a wheel was called urgent and how much
the number can be trusted.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from schemas.messages import ALARM_TIERS, AlarmTier, FlatResult, PolygonResult

KIP_KN = 4.448222


class Threshold(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    value: float
    unit: str
    source: str
    status: Literal["verified", "unverified", "site_choice"]


class AlarmPolicy(BaseModel):
    """Tier thresholds; the highest tier whose condition holds wins."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    version: str = "2026-12-13.1"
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
        source="thesis l.1353-1358: orders 15-25 below 20 dB already cause bogie faults")
    any_flat_tier: AlarmTier = Field(
        default="watch", description="tier of a confirmed flat whose size could not be estimated")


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
        elif polygon.level_db is not None and polygon.level_db < policy.polygon_level_watch.value:
            t = "watch"
        tier = _max_tier(tier, t)
        level = f"{polygon.level_db:.1f} dB" if polygon.level_db is not None else "level unknown"
        reasons.append(f"polygon order {polygon.order} at {level}")
    return tier, "; ".join(reasons) or "no defect found"
