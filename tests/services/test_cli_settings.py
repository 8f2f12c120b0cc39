"""The detector worker gets its sites, instance name and passage limit from the file, the
environment or the flags, and a bad value stops it with one line naming the field."""

import json
import threading

import pytest

from schemas.layout import hybrid_layout
from services import cli


class RecordingDetectService:
    """Stands in for services.detect.DetectService: keeps what the CLI passed."""

    calls: list = []

    def __init__(self, layouts, connect, data_dir, train=None, instance=None, max_passage_s=660.0):
        RecordingDetectService.calls.append({"sites": [lay.site for lay in layouts], "connect": connect,
                                             "instance": instance, "max_passage_s": max_passage_s})

    def run(self, stop) -> None:
        pass


@pytest.fixture
def detect_calls(monkeypatch, tmp_path):
    monkeypatch.setattr("services.detect.DetectService", RecordingDetectService)
    monkeypatch.setattr(cli, "stop_on_signals", threading.Event)
    for name in ("TRACKSIDE_CONFIG", "TRACKSIDE_LAYOUT", "TRACKSIDE_LAYOUTS", "TRACKSIDE_INSTANCE",
                 "TRACKSIDE_MAX_PASSAGE_S", "TRACKSIDE_CONNECT"):
        monkeypatch.delenv(name, raising=False)
    RecordingDetectService.calls = []
    return RecordingDetectService.calls


def _layout_file(tmp_path, site: str):
    path = tmp_path / f"{site}.json"
    path.write_text(json.dumps(hybrid_layout(site=site)))
    return path


def test_flags_give_the_worker_several_sites_its_name_and_its_passage_limit(detect_calls, tmp_path):
    a, b = _layout_file(tmp_path, "site-a"), _layout_file(tmp_path, "site-b")
    assert cli.main(["detect", "--layout", str(a), "--layout", str(b), "--instance", "w1",
                     "--max-passage-s", "120", "--data-dir", str(tmp_path)]) == 0
    assert detect_calls == [{"sites": ["site-a", "site-b"], "connect": ["tcp/127.0.0.1:7447"],
                             "instance": "w1", "max_passage_s": 120.0}]


def test_the_file_and_the_environment_give_the_same_and_flags_win(detect_calls, tmp_path, monkeypatch):
    a, b, c = (_layout_file(tmp_path, s) for s in ("site-a", "site-b", "site-c"))
    config = tmp_path / "trackside.toml"
    config.write_text(f'layouts = ["{a}", "{b}"]\ninstance = "from-file"\nmax_passage_s = 200\n'
                      f'data_dir = "{tmp_path}"\n')
    monkeypatch.setenv("TRACKSIDE_CONFIG", str(config))
    monkeypatch.setenv("TRACKSIDE_INSTANCE", "from-env")
    assert cli.main(["detect"]) == 0
    assert cli.main(["detect", "--layout", str(c), "--max-passage-s", "90"]) == 0
    assert detect_calls == [
        {"sites": ["site-a", "site-b"], "connect": ["tcp/127.0.0.1:7447"], "instance": "from-env",
         "max_passage_s": 200.0},
        {"sites": ["site-c"], "connect": ["tcp/127.0.0.1:7447"], "instance": "from-env", "max_passage_s": 90.0}]


def test_without_layouts_the_worker_serves_the_single_layout_setting(detect_calls, tmp_path, monkeypatch):
    monkeypatch.setenv("TRACKSIDE_LAYOUT", str(_layout_file(tmp_path, "site-x")))
    assert cli.main(["detect", "--data-dir", str(tmp_path)]) == 0
    assert detect_calls[0]["sites"] == ["site-x"]


@pytest.mark.parametrize("argv, env, field, source", [
    (["--max-passage-s", "-5"], {}, "max_passage_s", "command line"),
    (["--max-passage-s", "soon"], {}, "max_passage_s", "command line"),
    ([], {"TRACKSIDE_MAX_PASSAGE_S": "0"}, "max_passage_s", "environment"),
    ([], {"TRACKSIDE_INSTANCE": "a/b"}, "instance", "environment"),
    (["--instance", "two words"], {}, "instance", "command line"),
])
def test_a_bad_value_stops_the_worker_with_one_line_naming_the_field(detect_calls, tmp_path, monkeypatch, capsys,
                                                                      argv, env, field, source):
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    assert cli.main(["detect", "--data-dir", str(tmp_path), *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"'{field}' (from {source})" in err, err
    assert detect_calls == []


def test_two_layouts_of_one_site_are_refused_in_one_line(tmp_path, monkeypatch, capsys):
    # The real DetectService refuses them before it opens any Zenoh session.
    monkeypatch.setattr(cli, "stop_on_signals", threading.Event)
    a = _layout_file(tmp_path, "site-a")
    assert cli.main(["detect", "--layout", str(a), "--layout", str(a), "--data-dir", str(tmp_path)]) == 2
    assert "one layout per site" in capsys.readouterr().err
