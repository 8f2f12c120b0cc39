"""`trackside analyze` on an interchange folder made by the simulator."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

import interrogator_sim
from interrogator_sim import load_scenario, write_recording
from schemas.layout import default_layout
from schemas.messages import Report

SCENARIO = Path(interrogator_sim.__file__).with_name("scenarios") / "e2e_single_flat.json"


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rec")
    write_recording(load_scenario(SCENARIO), default_layout(), out)
    return out


def test_report_validates_and_names_the_flat_wheel(recording, tmp_path):
    out = tmp_path / "report.json"
    r = subprocess.run([sys.executable, "-m", "services.cli", "analyze", str(recording), "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout == ""  # logs go to stderr only
    data = json.loads(out.read_text())
    report = Report.model_validate(data)
    assert data["schema"] == "trackside.report/1"
    [passage] = report.passages
    truth = json.loads((recording / "truth.json").read_text())[0]
    assert passage.direction == truth["direction"]
    assert passage.axle_count == len(truth["axles"])
    expected = {(a["index"], w["side"]) for a in truth["axles"] for w in a["wheels"] if w["flats"]}
    found = {(a.index, w.side) for a in passage.axles for w in a.wheels if w.flat.detected}
    assert found == expected
    for axle in passage.axles:
        assert [w.side for w in axle.wheels] == ["left", "right"]


def test_report_goes_to_stdout_without_out(recording):
    r = subprocess.run([sys.executable, "-m", "services.cli", "analyze", str(recording)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    Report.model_validate(json.loads(r.stdout))
