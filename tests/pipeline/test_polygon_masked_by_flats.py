"""A flat's once-per-revolution impacts are not reported as a polygon on the healthy axle-mate."""

from pipeline.detect import masked_by_flats
from schemas.messages import FlatDefect, FlatResult, PolygonResult

FLAT = FlatResult(detected=True, defects=[FlatDefect(t_hit_s=1.0, depth_mm=0.2)])
ROUND = FlatResult(detected=False)
POLYGON = PolygonResult(detected=True, order=5, level_db=15.2, diameter_source="train.json")
CLEAN = PolygonResult(detected=False)


def test_a_polygon_on_the_mate_of_a_flat_is_not_judged_and_the_flat_wheel_keeps_its_own():
    flats = {(23, "right"): FLAT, (23, "left"): ROUND, (24, "left"): ROUND, (24, "right"): ROUND}
    polygons = {(23, "right"): POLYGON, (23, "left"): POLYGON, (24, "left"): POLYGON, (24, "right"): CLEAN}
    out = masked_by_flats(polygons, flats)
    assert out[(23, "right")] == POLYGON, "a flat wheel's own polygon verdict stays (it may be the polygon)"
    assert out[(23, "left")].status == "insufficient_data" and "axle-mate (right)" in out[(23, "left")].reason
    assert "order 5 at 15.2 dB" in out[(23, "left")].reason
    assert out[(24, "left")] == POLYGON, "a polygon on a wheelset without a flat stays"
    assert out[(24, "right")] == CLEAN
