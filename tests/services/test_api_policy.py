"""Alarm policy: per-site and per-vehicle-type rules, repeat-offender escalation, damage score."""

import pytest
from pydantic import ValidationError

from pipeline.alarm_policy import AlarmPolicy, PolicyRule, RepeatOffender, Threshold, damage_score, escalate, wheel_tier
from schemas.messages import FlatDefect, FlatResult, PolygonResult

NO_POLYGON = PolygonResult(detected=False)


def _flat(depth_mm):
    return FlatResult(detected=True, defects=[FlatDefect(t_hit_s=1.0, depth_mm=depth_mm)])


def _strict_freight_rule():
    return PolicyRule(name="freight on the mainline", site="mainline", vehicle_type="freight", thresholds={
        "flat_depth_urgent": Threshold(value=0.15, unit="mm", source="site choice", status="site_choice")})


def test_a_rule_applies_only_to_its_site_and_vehicle_type():
    policy = AlarmPolicy(rules=(_strict_freight_rule(),))
    flat = _flat(0.2)
    assert wheel_tier(flat, NO_POLYGON, policy.for_context("mainline", "freight"))[0] == "urgent"
    assert wheel_tier(flat, NO_POLYGON, policy.for_context("mainline", "emu"))[0] == "maintenance"
    assert wheel_tier(flat, NO_POLYGON, policy.for_context("depot", "freight"))[0] == "maintenance"
    assert policy.for_context("mainline", "freight").flat_depth_urgent.status == "site_choice"


def test_a_rule_naming_an_unknown_threshold_is_refused_by_name():
    with pytest.raises(ValidationError, match="flat_depth_urgnet"):
        PolicyRule(name="typo", thresholds={"flat_depth_urgnet": Threshold(value=1, unit="mm", source="x",
                                                                           status="site_choice")})


def test_every_threshold_says_its_source_and_whether_it_is_verified():
    policy = AlarmPolicy()
    for name in ("flat_depth_urgent", "impact_urgent", "polygon_level_maintenance"):
        t = getattr(policy, name)
        assert t.source and t.status in ("verified", "unverified", "site_choice")


@pytest.mark.parametrize("tier, earlier, expected", [
    ("watch", ["watch", "maintenance"], "maintenance"),
    ("maintenance", ["watch", "watch", "none"], "urgent"),
    ("watch", ["none", "watch"], "watch"),      # not consecutive
    ("watch", ["watch"], "watch"),              # not enough passages yet
    ("urgent", ["urgent", "urgent"], "urgent"),  # nothing above urgent
    ("none", ["urgent", "urgent"], "none"),     # a healthy passage is not escalated
])
def test_repeat_offender_escalation(tier, earlier, expected):
    raised, reason = escalate(tier, earlier, AlarmPolicy())
    assert raised == expected
    assert (reason is not None) == (expected != tier)


def test_escalation_length_and_steps_are_configurable():
    policy = AlarmPolicy(repeat_offender=RepeatOffender(passages=2, steps=2))
    assert escalate("watch", ["watch"], policy)[0] == "urgent"


def test_damage_score_decays_and_accumulates():
    policy = AlarmPolicy()
    score = 0.0
    for tier in ("urgent", "none", "none"):
        score = damage_score(score, tier, policy)
    assert score == pytest.approx(9.0 * 0.8 ** 2)
