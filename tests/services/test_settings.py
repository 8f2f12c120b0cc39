from pathlib import Path

import pytest

from services.settings import SettingsError, load_settings


def test_file_then_environment_then_command_line(tmp_path):
    f = tmp_path / "t.toml"
    f.write_text('connect = ["tcp/127.0.0.1:7000"]\ndata_dir = "/srv/a"\napi_port = 8100\n')
    s = load_settings(f, environ={"TRACKSIDE_DATA_DIR": "/srv/b"}, api_port=8200)
    assert s.connect == ["tcp/127.0.0.1:7000"]
    assert s.data_dir == Path("/srv/b")
    assert s.api_port == 8200


def test_environment_endpoints_are_comma_separated():
    s = load_settings(environ={"TRACKSIDE_CONNECT": "tcp/127.0.0.1:7001, tcp/127.0.0.1:7002"})
    assert s.connect == ["tcp/127.0.0.1:7001", "tcp/127.0.0.1:7002"]


@pytest.mark.parametrize("environ, field, source", [
    ({"TRACKSIDE_API_PORT": "eighty"}, "api_port", "environment"),
    ({"TRACKSIDE_CONNECT": "tcp/10.0.0.5:7447"}, "connect", "environment"),
    ({"TRACKSIDE_CONNECT": "tcp/127.0.0.1:0"}, "connect", "environment"),
])
def test_bad_values_name_the_field_and_where_they_came_from(environ, field, source):
    with pytest.raises(SettingsError) as err:
        load_settings(environ=environ)
    assert repr(field) in str(err.value) and source in str(err.value)


def test_unknown_keys_in_the_file_are_refused(tmp_path):
    f = tmp_path / "t.toml"
    f.write_text('conect = ["tcp/127.0.0.1:7000"]\n')
    with pytest.raises(SettingsError, match="'conect'.*t.toml"):
        load_settings(f, environ={})


# --------------------------------------------------------------------------- detector worker
def test_detector_worker_fields_from_file_then_environment_then_command_line(tmp_path):
    f = tmp_path / "t.toml"
    f.write_text('layouts = ["/etc/a.json", "/etc/b.json"]\ninstance = "cab-1-detect-1"\nmax_passage_s = 300\n')
    from_file = load_settings(f, environ={})
    assert from_file.layouts == [Path("/etc/a.json"), Path("/etc/b.json")]
    assert (from_file.instance, from_file.max_passage_s) == ("cab-1-detect-1", 300.0)
    environ = {"TRACKSIDE_LAYOUTS": "/srv/c.json, /srv/d.json", "TRACKSIDE_INSTANCE": "cab-1-detect-2",
               "TRACKSIDE_MAX_PASSAGE_S": "400"}
    from_env = load_settings(f, environ=environ)
    assert from_env.layouts == [Path("/srv/c.json"), Path("/srv/d.json")]
    assert (from_env.instance, from_env.max_passage_s) == ("cab-1-detect-2", 400.0)
    from_flags = load_settings(f, environ=environ, layouts=[Path("/x.json")], instance="w3", max_passage_s="500")
    assert (from_flags.layouts, from_flags.instance, from_flags.max_passage_s) == ([Path("/x.json")], "w3", 500.0)


def test_detector_worker_defaults():
    s = load_settings(environ={})
    assert (s.layouts, s.instance, s.max_passage_s) == ([], None, 660.0)


@pytest.mark.parametrize("environ, field", [
    ({"TRACKSIDE_MAX_PASSAGE_S": "0"}, "max_passage_s"),
    ({"TRACKSIDE_MAX_PASSAGE_S": "ten minutes"}, "max_passage_s"),
    ({"TRACKSIDE_INSTANCE": "detect/1"}, "instance"),  # two key chunks
    ({"TRACKSIDE_INSTANCE": "*"}, "instance"),  # a wildcard would claim every passage
])
def test_bad_detector_worker_values_name_the_field(environ, field):
    with pytest.raises(SettingsError, match=f"'{field}' \\(from environment\\)"):
        load_settings(environ=environ)


def test_the_example_configuration_in_deploy_is_valid():
    example = Path(__file__).resolve().parents[2] / "deploy" / "trackside.toml"
    s = load_settings(example, environ={})
    assert s.data_dir == Path("/var/lib/trackside") and s.layouts and s.max_passage_s > 600
