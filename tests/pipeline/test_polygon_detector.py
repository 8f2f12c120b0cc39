"""Polygon detector on simulated passages (simulator -> segmentation -> detector)."""

import json

import numpy as np
import pytest
from pydantic import ValidationError

from interrogator_sim import SimBlock, Simulator, load_scenario
from pipeline.polygon import PolygonParams, PolygonSiteState, detect_polygons
from pipeline.segmentation import Segmenter
from schemas.layout import default_layout
from schemas.messages import PassageRecord, WheelWindow

LAYOUT = default_layout()
POLYGON_WHEEL = (6, "right")


def _background(seed: int, axles: int) -> dict:
    """Healthy treads (thesis Fig. 4.5-like): orders 1-3 at 10-20 dB, 4-40 at -5..8 dB."""
    rng = np.random.default_rng(seed)
    wheels = {}
    for axle in range(1, axles + 1):
        for side in ("left", "right"):
            levels = np.concatenate([rng.uniform(10, 20, 3), rng.uniform(-5, 8, 37)])
            wheels[f"{axle}/{side}"] = {"polygon": [
                {"order": n + 1, "level_db": round(float(levels[n]), 1),
                 "phase_deg": round(float(rng.uniform(0, 360)), 1)} for n in range(40)]}
    return wheels


def _passage(wheels: dict, speed_kmh: float, seed: int) -> tuple[PassageRecord, list[WheelWindow]]:
    scenario = load_scenario({
        "schema": "trackside.scenario/1", "seed": seed, "quiet_before_s": 1.0, "quiet_after_s": 1.0,
        "trains": [{"consist": "emu8", "vehicles": 3, "speed_kmh": speed_kmh, "gap_before_s": 0.0,
                    "wheels": wheels}]})
    segmenter = Segmenter(LAYOUT)
    events = []
    for item in Simulator(scenario, LAYOUT).stream():
        if isinstance(item, SimBlock):
            events += segmenter.feed(item.group, item.first_sample_index, item.t0_s, item.wavelengths_nm)
    events += segmenter.flush()
    records = [e for e in events if isinstance(e, PassageRecord)]
    assert len(records) == 1
    return records[0], [e for e in events if isinstance(e, WheelWindow)]


@pytest.fixture(scope="module")
def healthy():
    return _passage({}, 60.0, seed=41)


@pytest.fixture(scope="module")
def polygonal():
    return _passage({f"{POLYGON_WHEEL[0]}/{POLYGON_WHEEL[1]}": {"polygon": [
        {"order": 20, "level_db": 26.0, "phase_deg": 40.0}]}}, 60.0, seed=42)


@pytest.fixture(scope="module")
def rough():
    """Every wheel with healthy background roughness, one with a 20 dB 20th-order polygon (thesis
    wheel 12), at the thesis's blind-test speed.  (The 18 dB wheel needs a full train's healthy
    reference: bench/polygon_blind_test.py.)"""
    wheels = _background(5, 12)
    key = f"{POLYGON_WHEEL[0]}/{POLYGON_WHEEL[1]}"
    wheels[key]["polygon"] = [p for p in wheels[key]["polygon"] if p["order"] != 20] + [
        {"order": 20, "level_db": 20.0, "phase_deg": 200.0}]
    return _passage(wheels, 20.0, seed=43)


def test_a_20_db_polygon_stands_out_from_healthy_roughness_at_20_kmh(rough):
    passage, windows = rough
    results, _ = detect_polygons(LAYOUT, passage, windows, PolygonParams(), None)
    assert [k for k, r in results.items() if r.polygon.detected] == [POLYGON_WHEEL]
    verdict = results[POLYGON_WHEEL].polygon
    assert abs(verdict.order - 20) <= 1
    assert verdict.level_db == pytest.approx(20.0, abs=3.0)
    # A healthy wheel's excess around order 20 reads as roughness well below the polygon level.
    levels = results[(POLYGON_WHEEL[0] + 1, POLYGON_WHEEL[1])].spectrum["wheel_force"]["level_db"]
    assert all(v is None or v < PolygonParams().min_level_db - 3 for v in levels[17:22])


def test_a_healthy_train_gives_no_detection_and_every_wheel_is_judged(healthy):
    passage, windows = healthy
    results, state = detect_polygons(LAYOUT, passage, windows, PolygonParams(), None)
    assert len(results) == len(windows) == 24
    assert [k for k, r in results.items() if r.polygon.detected] == []
    assert all(r.polygon.status == "judged" for r in results.values())
    assert all(r.polygon.diameter_source == "nominal" for r in results.values())
    assert state.trains == 1 and state.baselines


def test_a_26_db_20th_order_wheel_is_found_with_order_and_level(polygonal):
    passage, windows = polygonal
    results, _ = detect_polygons(LAYOUT, passage, windows, PolygonParams(), None)
    verdict = results[POLYGON_WHEEL].polygon
    assert verdict.detected and verdict.status == "judged"
    assert abs(verdict.order - 20) <= 1
    assert verdict.level_db == pytest.approx(26.0, abs=3.0)
    assert [k for k, r in results.items() if r.polygon.detected] == [POLYGON_WHEEL]
    spectrum = results[POLYGON_WHEEL].spectrum
    json.dumps(spectrum)  # stored with the verdict
    assert set(spectrum["layouts"]) == {"rosette", "vertical", "rail_base"}
    assert len(spectrum["layouts"]["rail_base"]) == 5
    base = spectrum["layouts"]["rail_base"]["SF11"]["pi"]
    assert base[0] is None  # order 1 is not judgeable within a 2.5 m window
    assert max(range(15, 26), key=lambda h: base[h - 1]) in range(18, 23)


def test_site_state_round_trips_and_carries_the_baseline(healthy, polygonal):
    passage, windows = healthy
    _, state = detect_polygons(LAYOUT, passage, windows, PolygonParams(), None)
    restored = PolygonSiteState.from_json(json.loads(json.dumps(state.to_json())))
    assert restored == state
    passage2, windows2 = polygonal
    results, state2 = detect_polygons(LAYOUT, passage2, windows2, PolygonParams(), restored)
    assert results[POLYGON_WHEEL].polygon.detected
    assert state2.trains == 2
    with pytest.raises(ValueError, match="schema"):
        PolygonSiteState.from_json({"schema": "something/9"})


def test_unknown_speed_is_insufficient_data_not_healthy(healthy):
    passage, windows = healthy
    broken = [WheelWindow(w.header.model_copy(update={"speed_kmh": float("nan")}), w.strain_ue)
              if (w.header.axle_index, w.header.side) == (3, "left") else w for w in windows]
    results, _ = detect_polygons(LAYOUT, passage, broken, PolygonParams(), None)
    verdict = results[(3, "left")].polygon
    assert verdict.status == "insufficient_data" and not verdict.detected
    assert "speed" in verdict.reason
    assert results[(4, "left")].polygon.status == "judged"


def test_a_window_with_every_grating_lost_is_insufficient_data(healthy):
    passage, windows = healthy
    lost = [WheelWindow(w.header, {g: np.full_like(a, np.nan) for g, a in w.strain_ue.items()})
            if (w.header.axle_index, w.header.side) == (5, "right") else w for w in windows]
    results, _ = detect_polygons(LAYOUT, passage, lost, PolygonParams(), None)
    verdict = results[(5, "right")].polygon
    assert verdict.status == "insufficient_data" and not verdict.detected
    assert "not judged" in verdict.reason


def test_diameter_comes_from_train_json_then_consist_default(healthy):
    passage, windows = healthy
    results, _ = detect_polygons(LAYOUT, passage, windows, PolygonParams(), None,
                                 train={"schema": "trackside.train/1", "wheel_diameter_m": 0.92})
    assert {r.polygon.diameter_source for r in results.values()} == {"train.json"}
    results, _ = detect_polygons(LAYOUT, passage, windows, PolygonParams(consist_default_diameter_m=0.92), None)
    assert {r.polygon.diameter_source for r in results.values()} == {"consist_default"}
    with pytest.raises(ValueError, match="wheel_diameter_m"):
        detect_polygons(LAYOUT, passage, windows, PolygonParams(), None, train={"wheel_diameter_m": 92})


def test_params_are_json_and_bad_values_name_the_field():
    params = PolygonParams()
    assert PolygonParams.model_validate_json(params.model_dump_json()) == params
    with pytest.raises(ValidationError, match="force_reach_m"):
        PolygonParams(force_reach_m=0.0)
    with pytest.raises(ValidationError, match="dft_pad"):
        PolygonParams(dft_pad=0)


def test_a_faulty_end_grating_of_each_rail_still_leaves_every_wheel_judged(polygonal):
    passage, windows = polygonal
    layout = LAYOUT.model_copy(update={"sensors": [s.model_copy(update={"faulty": s.id in {"NF01", "SF21"}})
                                                   for s in LAYOUT.sensors]})
    results, _ = detect_polygons(layout, passage, windows, PolygonParams(), None)
    assert all(r.polygon.status == "judged" for r in results.values())
    assert [k for k, r in results.items() if r.polygon.detected] == [POLYGON_WHEEL]
    assert results[POLYGON_WHEEL].polygon.level_db == pytest.approx(26.0, abs=3.0)
