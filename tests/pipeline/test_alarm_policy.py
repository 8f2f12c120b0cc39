"""The alarm policy refuses thresholds that would alarm every wheel or skip a tier."""

import pytest

from pipeline.alarm_policy import AlarmPolicy, PolicyRule


@pytest.mark.parametrize("bad, message", [
    ({"flat_depth_urgent": {"value": -0.1, "unit": "mm", "source": "x", "status": "site_choice"}},
     "flat_depth_urgent must be positive"),
    ({"impact_maintenance": {"value": 500.0, "unit": "kN", "source": "x", "status": "site_choice"}},
     "impact_maintenance .* is above impact_urgent"),
    ({"flat_depth_maintenance": {"value": float("nan"), "unit": "mm", "source": "x", "status": "site_choice"}},
     "finite"),
])
def test_a_policy_that_would_alarm_every_wheel_or_skip_a_tier_is_refused(bad, message):
    with pytest.raises(ValueError, match=message):
        AlarmPolicy.model_validate(bad)


def test_a_rule_with_a_negative_size_is_refused():
    with pytest.raises(ValueError, match="impact_urgent must be positive"):
        PolicyRule(name="broken", thresholds={"impact_urgent": {"value": 0.0, "unit": "kN", "source": "x",
                                                                "status": "site_choice"}})
