import numpy as np
import pytest

from schemas.messages import (GroupWindowHeader, PassageRecord, Report, WheelWindow, WindowHeader,
                              build_report)


def _window():
    header = WindowHeader(passage_id="demo-site/2026-12-13T08:15:02.120Z", site="demo-site", layout_id=7,
                          axle_index=3, side="right", rail="south", direction="+x", t_center_s=1.5,
                          speed_kmh=40.0, groups=[
                              GroupWindowHeader(group="foot", rate_hz=5000, first_sample_index=10, t0_s=0.002,
                                                sensor_ids=["SF01", "SF02"], frame_count=4),
                              GroupWindowHeader(group="web", rate_hz=1000, first_sample_index=2, t0_s=0.002,
                                                sensor_ids=["SWO1"], frame_count=1)])
    foot = np.arange(8, dtype=float).reshape(4, 2)
    foot[1, 1] = np.nan
    return WheelWindow(header, {"foot": foot, "web": np.array([[3.5]])})


def test_window_round_trip_keeps_header_and_every_value():
    w = _window()
    back = WheelWindow.decode(w.encode())
    assert back.header == w.header
    assert back.strain_ue["foot"].tobytes() == w.strain_ue["foot"].tobytes()
    assert back.strain_ue["web"][0, 0] == 3.5


@pytest.mark.parametrize("cut", [0, 5, 20, -1])
def test_truncated_or_padded_windows_are_refused(cut):
    payload = _window().encode()
    bad = payload[:cut] if cut >= 0 else payload + b"\0"
    with pytest.raises(ValueError):
        WheelWindow.decode(bad)


def test_a_false_trigger_is_not_a_train_in_the_report():
    false_trigger = PassageRecord(passage_id="demo-site/1970-01-01T00:00:01.000Z", site="demo-site",
                                  layout_id=1, t_start_s=1.0, t_end_s=3.0, direction="+x", axle_count=0,
                                  axles=[], degraded=["no axle found (false trigger)"])
    report = build_report([false_trigger], [], "0.1.0")
    assert report.passages == []
    Report.model_validate(report.model_dump(by_alias=True))
