"""Flat depth estimate: the impact-point amplitude fit, the depth relation, and end-to-end accuracy."""

import math

import numpy as np
import pytest

from pipeline.flat import FlatParams, detect_flats
from pipeline.flat.estimates import bending_decay, depth_mm, impact_amplitude_ue
from pipeline.segmentation import Segmenter
from schemas.messages import PassageRecord, WheelWindow

from tests.pipeline.conftest import feed_blocks, scenario, simulate

GRATINGS = ("NF10", "NF11", "NF12", "NF14")
GRATING_X_M = np.array([1.35, 1.5, 1.65, 1.95])


def test_bending_decay_is_the_beam_moment_shape():
    assert bending_decay(np.array([0.0]), 1.33)[0] == 1.0
    # the moment of a beam on an elastic foundation changes sign at beta x = pi / 4
    assert bending_decay(np.array([-math.pi / 4]), 1.0)[0] == pytest.approx(0.0, abs=1e-15)
    assert bending_decay(np.array([0.15]), 1.33)[0] == pytest.approx(0.64, abs=0.01)


def test_impact_amplitude_between_two_gratings_is_their_peak_over_the_decay():
    params = FlatParams()
    # impact midway between NF11 and NF12: both 0.075 m away, equal peaks; NF14 is out of reach
    peaks = {"NF11": 40.0, "NF12": 40.0, "NF14": 90.0}
    decay = math.exp(-1.33 * 0.075) * (math.cos(1.33 * 0.075) - math.sin(1.33 * 0.075))
    assert impact_amplitude_ue(peaks, GRATINGS, GRATING_X_M, 1.575, params) == pytest.approx(40.0 / decay)


def test_impact_amplitude_is_the_least_squares_fit_over_the_gratings_in_reach():
    params = FlatParams()
    peaks = {"NF10": 20.0, "NF11": 50.0, "NF12": 30.0}
    mu = [1.0, math.exp(-0.1995) * (math.cos(0.1995) - math.sin(0.1995))]  # 0 and 0.15 m
    expected = (mu[1] * 20.0 + mu[0] * 50.0 + mu[1] * 30.0) / (2 * mu[1] ** 2 + mu[0] ** 2)
    assert impact_amplitude_ue(peaks, GRATINGS, GRATING_X_M, 1.5, params) == pytest.approx(expected)


def test_impact_amplitude_falls_back_to_the_nearest_grating_out_of_reach():
    params = FlatParams()
    at_0_3 = math.exp(-0.399) * (math.cos(0.399) - math.sin(0.399))
    assert impact_amplitude_ue({"NF14": 30.0}, GRATINGS, GRATING_X_M, 1.65, params) == pytest.approx(30.0 / at_0_3)


def test_impact_amplitude_rejects_bad_input():
    with pytest.raises(ValueError, match="no grating peaks"):
        impact_amplitude_ue({}, GRATINGS, GRATING_X_M, 1.5, FlatParams())
    with pytest.raises(ValueError, match=r"\['SF01'\]"):
        impact_amplitude_ue({"SF01": 3.0}, GRATINGS, GRATING_X_M, 1.5, FlatParams())


def test_depth_relation_uses_every_term():
    params = FlatParams(depth_coefficients=(0.1, 0.5, -0.2), depth_quadratic_coefficients=(0.01, 0.02),
                        depth_speed_cubic_coefficient=0.003, depth_load_exponent=0.3,
                        depth_load_speed_coefficient=-0.1, depth_reference_load_kN=70.0)
    la, lv, lp = math.log(20.0), math.log(10.0), math.log(35.0 / 70.0)
    speed_terms = -0.2 * lv + 0.02 * lv ** 2 + 0.003 * lv ** 3
    expected = math.exp(0.1 + 0.5 * la + 0.01 * la ** 2 + speed_terms + (0.3 - 0.1 * lv) * lp)
    assert depth_mm(20.0, 10.0, 35.0, params) == pytest.approx(expected, rel=1e-12)
    # no load estimate: the reference load, so the load terms vanish
    assert depth_mm(20.0, 10.0, None, params) == pytest.approx(
        math.exp(0.1 + 0.5 * la + 0.01 * la ** 2 + speed_terms), rel=1e-12)


def test_depth_relation_is_held_at_the_calibrated_speeds():
    params = FlatParams()
    assert depth_mm(30.0, 5 / 3.6, 70.0, params) == depth_mm(30.0, 10 / 3.6, 70.0, params)
    assert depth_mm(30.0, 160 / 3.6, 70.0, params) == depth_mm(30.0, 120 / 3.6, 70.0, params)
    assert depth_mm(30.0, 15 / 3.6, 70.0, params) != depth_mm(30.0, 10 / 3.6, 70.0, params)
    with pytest.raises(ValueError, match="depth_speed_range_kmh"):
        FlatParams(depth_speed_range_kmh=(50.0, 20.0))


def test_depth_rejects_non_positive_anomaly_or_speed():
    with pytest.raises(ValueError, match="positive anomaly and speed"):
        depth_mm(0.0, 10.0, 70.0, FlatParams())
    with pytest.raises(ValueError, match="positive anomaly and speed"):
        depth_mm(10.0, float("nan"), 70.0, FlatParams())


def test_calibrated_depth_rises_with_the_anomaly_over_the_calibrated_range():
    depths = [depth_mm(a, 10.0, 70.0, FlatParams()) for a in np.geomspace(3.0, 300.0, 30)]
    assert np.all(np.diff(depths) > 0)


def _estimated_depth(layout, consist, speed_kmh, flat):
    data = scenario([{"consist": consist, "vehicles": 1, "speed_kmh": speed_kmh, "gap_before_s": 0.5,
                      "wheels": {"1/left": {"flats": [flat]}}}], seed=23)
    blocks, _ = simulate(data)
    events = feed_blocks(Segmenter(layout), blocks)
    passage, = [e for e in events if isinstance(e, PassageRecord)]
    windows = [e for e in events if isinstance(e, WheelWindow)]
    results, _ = detect_flats(layout, passage, windows, FlatParams(), None)
    detected = sorted(k for k, r in results.items() if r.flat.detected)
    assert detected == [(1, "left")]
    return results[(1, "left")].flat.defects[0].depth_mm


# The impact 5 deg (~4 cm) off the array-middle grating: the estimate must carry it to the impact.
@pytest.mark.parametrize("consist, speed_kmh, kind", [("freight4_loaded", 20, "fresh"),
                                                      ("emu8", 100, "fresh"),
                                                      ("emu8", 100, "rounded")])
def test_mid_range_flat_depth_within_30_percent(layout, consist, speed_kmh, kind):
    depth = _estimated_depth(layout, consist, speed_kmh, {"depth_mm": 0.22, "kind": kind, "position_deg": 5.0})
    assert depth == pytest.approx(0.22, rel=0.3)
