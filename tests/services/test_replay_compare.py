"""Replay's verdict comparison tells a changed verdict from estimates another build computed slightly apart."""

from pathlib import Path

from schemas.messages import FlatDefect, FlatResult, PolygonResult, WheelVerdict
from services.replay import ReplayDiff, compare_verdicts, numbers_apart

PID = "demo-site/2026-12-13T08:15:02.120Z"


def _verdict(depth_mm: float | None, alarm: str = "maintenance", load_kN: float = 71.2) -> WheelVerdict:
    defects = [FlatDefect(t_hit_s=13.83, depth_mm=depth_mm, length_mm=39.0, kind="fresh")] if depth_mm else []
    return WheelVerdict(passage_id=PID, site="demo-site", axle_index=1, side="left", rail="north", t_s=13.1,
                        speed_kmh=49.8, static_load_kN=load_kN,
                        flat=FlatResult(detected=bool(defects), defects=defects),
                        polygon=PolygonResult(detected=False), alarm=alarm, software_version="0.1.0",
                        config_version="abc")


def _diff(recorded: WheelVerdict, replayed: WheelVerdict) -> ReplayDiff:
    differences, estimates_rel = compare_verdicts({(1, "left"): recorded}, {(1, "left"): replayed})
    return ReplayDiff(Path("p.mcap"), {}, {}, differences, [], estimates_rel)


def test_numbers_apart_measures_only_numbers_of_equal_structures():
    assert numbers_apart({"a": [1.0, "x", None]}, {"a": [1.0, "x", None]}) == 0.0
    assert numbers_apart({"a": [2.0, "x"]}, {"a": [2.000002, "x"]}) == abs(2.0 - 2.000002) / 2.000002
    assert numbers_apart({"a": 1.0}, {"b": 1.0}) is None
    assert numbers_apart([1.0], [1.0, 2.0]) is None
    assert numbers_apart("fresh", "rounded") is None
    assert numbers_apart(True, 1) is None and numbers_apart(None, 0.0) is None


def test_estimates_computed_slightly_apart_are_the_same_verdict():
    # a session-4 recording replayed by the session-5 build: depth 3.8e-6 apart, loads 1e-11
    diff = _diff(_verdict(0.24057359221968705), _verdict(0.24057451419240222, load_kN=71.2 * (1 - 1e-11)))
    assert not diff.identical and len(diff.differences) == 2  # still listed: the replay is not bit-exact
    assert diff.estimates_rel == (0.24057451419240222 - 0.24057359221968705) / 0.24057451419240222
    assert "same verdicts: only estimates differ, by at most 3.8e-06 relative" in diff.render()


def test_a_changed_verdict_is_not_called_the_same():
    for replayed in (_verdict(0.2123456789, alarm="urgent"), _verdict(0.25), _verdict(None, alarm="none")):
        diff = _diff(_verdict(0.2123456789), replayed)
        assert diff.estimates_rel is None and "same verdicts" not in diff.render()
    differences, estimates_rel = compare_verdicts({(1, "left"): _verdict(0.2)}, {})
    assert differences == ["axle 1 left: recorded maintenance, replay found no such wheel"] and estimates_rel is None


def test_identical_verdicts_say_so():
    diff = _diff(_verdict(0.2), _verdict(0.2))
    assert diff.identical and diff.estimates_rel is None
    assert diff.render().endswith("identical: every wheel gets the same verdict")
