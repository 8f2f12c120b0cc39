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
