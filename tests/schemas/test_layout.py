import json

import pytest

from schemas.layout import LayoutError, default_layout, hybrid_layout, load_layout, parse_layout


def test_default_layout_is_the_thesis_66_fbg_hybrid():
    layout = default_layout()
    assert len(layout.sensors) == 66
    foot = layout.sensors_in("foot")
    web = layout.sensors_in("web")
    assert len(foot) == 42 and len(web) == 24
    assert layout.group("foot").rate_hz == 5000 and layout.group("web").rate_hz == 1000
    north_x = sorted(s.x_m for s in foot if s.rail == "north")
    assert north_x[0] == 0.0 and north_x[-1] == 3.0 and len(north_x) == 21
    mounts = [s.mount for s in web if s.rail == "south"]
    assert mounts.count("web_rosette") == 8 and mounts.count("web_vertical") == 4


def test_shipped_file_matches_the_builder():
    assert default_layout() == parse_layout(hybrid_layout())


def test_gratings_on_one_fibre_never_cross_under_300_microstrain():
    layout = default_layout()
    for rail in ("north", "south"):
        for group in ("foot", "web"):
            lam = sorted(s.lambda0_nm for s in layout.sensors_in(group) if s.rail == rail)
            assert min(b - a for a, b in zip(lam, lam[1:])) > 2 * 0.3


def test_sides_follow_left_rail_facing_plus_x():
    layout = default_layout()  # north is left for +x
    assert layout.rail_side("north", "+x") == "left"
    assert layout.rail_side("north", "-x") == "right"
    assert layout.side_rail("left", "-x") == "south"


@pytest.mark.parametrize("edit, field", [
    (lambda d: d["sensors"][3].update(rail="east"), "sensors.3.rail"),
    (lambda d: d["sensors"][0].update(group="nope"), "sensors.0.group"),
    (lambda d: d.pop("groups"), "groups"),
    (lambda d: d.update(schema="trackside.layout/9"), "schema"),
    (lambda d: d["sensors"][22].pop("angle_deg"), "sensors.22"),
    (lambda d: d["sensors"][1].update(id="NF01"), "duplicate id 'NF01'"),
    (lambda d: d.update(sleepers_x_m=[0.0, 0.6, 0.3]), "strictly increasing"),
    (lambda d: d["groups"][0].update(rate_hz=-1), "groups.0.rate_hz"),
])
def test_a_bad_layout_fails_with_a_message_naming_the_field(tmp_path, edit, field):
    data = hybrid_layout()
    edit(data)
    path = tmp_path / "layout.json"
    path.write_text(json.dumps(data))
    with pytest.raises(LayoutError) as err:
        load_layout(path)
    assert field in str(err.value)
    assert str(path) in str(err.value)


def test_unreadable_layout_files_give_one_line_errors(tmp_path):
    with pytest.raises(LayoutError, match="no such file"):
        load_layout(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(LayoutError, match="not valid JSON"):
        load_layout(bad)


def test_layout_id_changes_with_the_layout():
    a = parse_layout(hybrid_layout())
    data = hybrid_layout()
    data["sensors"][0]["x_m"] = 0.01
    assert parse_layout(data).layout_id() != a.layout_id()
