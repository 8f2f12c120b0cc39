"""The depth estimate's sharpness (impact pulse frequency), sleeper-bay terms and kind model."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.detect import DetectorConfig
from pipeline.flat import FlatParams, detect_flats
from pipeline.flat.detector import unusable_gratings
from pipeline.flat.estimates import (depth_mm, flat_length_mm, flat_size, hit_impact_frequencies_hz, pulse_frequency_hz,
                                     sleeper_cosine_at)
from pipeline.flat.params import DEPTH_TERMS, KIND_TERMS
from pipeline.flat.wheel import prepare_wheels
from pipeline.segmentation import Segmenter
from schemas.messages import PassageRecord, WheelWindow

from tests.pipeline.conftest import feed_blocks, scenario, simulate

RATE_HZ = 5000.0


def test_pulse_frequency_of_sampled_sinusoids():
    n = np.arange(400)
    # cos(pi n / 2) = 1, 0, -1, 0, ...: every difference squared is 1, the mean square 1/2
    assert pulse_frequency_hz(np.cos(np.pi * n / 2), RATE_HZ) == pytest.approx(RATE_HZ / 4, rel=1e-12)
    # alternating signs: the Nyquist frequency
    assert pulse_frequency_hz(3.0 * (-1.0) ** n, RATE_HZ) == pytest.approx(RATE_HZ / 2, rel=1e-12)
    assert pulse_frequency_hz(np.sin(2 * np.pi * 300.0 * n / RATE_HZ), RATE_HZ) == pytest.approx(300.0, rel=0.01)


def test_a_sharp_edged_pulse_has_a_higher_slope_frequency():
    box = np.array([0.0, 0, 1, 1, 1, 1, 0, 0])
    # mean square 4/8, differences 0 1 0 0 0 -1 0: mean square 2/7
    assert pulse_frequency_hz(box, RATE_HZ) == pytest.approx(RATE_HZ / math.pi * math.asin(math.sqrt(4 / 7) / 2))
    # the slope's differences 1 -1 0 0 -1 1: mean square 4/6 over the slope's 2/7
    assert pulse_frequency_hz(np.diff(box), RATE_HZ) == pytest.approx(
        RATE_HZ / math.pi * math.asin(math.sqrt(7 / 3) / 2))


def test_pulse_frequency_leaves_out_lost_samples_and_refuses_empty_pulses():
    x = np.cos(np.pi * np.arange(40) / 2)
    x[[5, 6]] = np.nan
    # every remaining difference is still +-1 and the mean square still 1/2
    assert pulse_frequency_hz(x, RATE_HZ) == pytest.approx(RATE_HZ / 4, rel=1e-12)
    assert pulse_frequency_hz(np.array([1.0, np.nan, np.nan, 2.0]), RATE_HZ) is None
    assert pulse_frequency_hz(np.zeros(50), RATE_HZ) is None


def test_hit_frequency_is_measured_on_the_strongest_grating_around_the_hit():
    residual = np.zeros((1000, 3))
    residual[:, 0] = (-1.0) ** np.arange(1000)  # Nyquist everywhere on the weaker grating
    # rate / 4 around sample 500 of its segment: +-1 in pairs, so over any 21 samples the mean square is 1
    # and the squared differences are 0 and 4 in turn (mean 2)
    residual[480:521, 1] = np.sqrt(2.0) * np.cos(np.pi * np.arange(41) / 2 + np.pi / 4)
    wheel = SimpleNamespace(grating_ids=("NF01", "NF02", "NF03"), t0_s=2.0, rate_hz=RATE_HZ,
                            segment_start=np.array([0, 100, 0]), speed_mps=10.0, residual_ue=residual)
    params = FlatParams(impact_frequency_reach_m=0.02)  # +-10 samples at 10 m/s and 5 kHz
    t_s = 2.0 + 600 / RATE_HZ  # window sample 600 = sample 500 of NF02's segment
    # a pure tone: the slope has the pulse's frequency
    assert hit_impact_frequencies_hz(wheel, t_s, {"NF01": 5.0, "NF02": 9.0}, params) == (
        pytest.approx(RATE_HZ / 4), pytest.approx(RATE_HZ / 4))
    assert hit_impact_frequencies_hz(wheel, t_s, {"NF01": 9.0, "NF02": 5.0}, params) == (
        pytest.approx(RATE_HZ / 2), pytest.approx(RATE_HZ / 2))


def test_sleeper_cosine_is_one_over_a_sleeper_and_minus_one_mid_span():
    sleepers = [0.0, 0.6, 1.2, 1.8]
    assert sleeper_cosine_at(1.2, sleepers) == pytest.approx(1.0)
    assert sleeper_cosine_at(0.9, sleepers) == pytest.approx(-1.0)
    assert sleeper_cosine_at(0.75, sleepers) == pytest.approx(0.0, abs=1e-12)
    assert sleeper_cosine_at(0.1, sleepers) == pytest.approx(math.cos(2 * math.pi * 0.1 / 0.6))


def test_depth_sharpness_and_sleeper_terms():
    params = FlatParams(depth_frequency_coefficients=(-0.5, 0.2, 0.03), depth_slope_frequency_coefficients=(0.4, -0.1),
                        depth_reference_impact_hz=800.0, depth_sleeper_coefficient=-0.07,
                        depth_kind_weights=())  # the pooled relation
    lv, lf, lg = math.log(10.0), math.log(400.0 / 800.0), math.log(1600.0 / 800.0)
    plain = depth_mm(20.0, 10.0, 70.0, params)
    assert depth_mm(20.0, 10.0, 70.0, params, impact_hz=400.0) == pytest.approx(
        plain * math.exp((-0.5 + 0.2 * lv + 0.03 * lv ** 2) * lf), rel=1e-12)
    assert depth_mm(20.0, 10.0, 70.0, params, impact_hz=400.0, slope_hz=1600.0) == pytest.approx(
        plain * math.exp((-0.5 + 0.2 * lv + 0.03 * lv ** 2) * lf + (0.4 - 0.1 * lv) * lg), rel=1e-12)
    assert depth_mm(20.0, 10.0, 70.0, params, sleeper_cosine=-1.0) == pytest.approx(plain * math.exp(0.07), rel=1e-12)
    # unknown frequency: the reference frequency; unknown sleepers: the bay mean, 0
    assert depth_mm(20.0, 10.0, 70.0, params, impact_hz=800.0, slope_hz=800.0, sleeper_cosine=0.0) == plain


def test_depth_rejects_bad_sharpness_or_sleeper_input():
    with pytest.raises(ValueError, match="impact_hz"):
        depth_mm(20.0, 10.0, 70.0, FlatParams(), impact_hz=0.0)
    with pytest.raises(ValueError, match="slope_hz"):
        depth_mm(20.0, 10.0, 70.0, FlatParams(), slope_hz=float("nan"))
    with pytest.raises(ValueError, match="sleeper_cosine"):
        depth_mm(20.0, 10.0, 70.0, FlatParams(), sleeper_cosine=1.5)


def test_a_rounded_flat_strikes_more_smoothly_than_a_fresh_one(layout):
    """Same depth, same wheel, same speed: the rounded flat's impact pulse has the lower frequency."""
    flats = {"1/left": {"flats": [{"depth_mm": 0.25, "kind": "fresh", "position_deg": 5.0}]},
             "2/right": {"flats": [{"depth_mm": 0.25, "kind": "rounded", "position_deg": 120.0}]}}
    data = scenario([{"consist": "emu8", "vehicles": 1, "speed_kmh": 60, "gap_before_s": 0.5, "wheels": flats}],
                    seed=29, faults={})
    blocks, _ = simulate(data)
    events = feed_blocks(Segmenter(layout), blocks)
    passage, = [e for e in events if isinstance(e, PassageRecord)]
    windows = [e for e in events if isinstance(e, WheelWindow)]
    params = FlatParams()
    results, _ = detect_flats(layout, passage, windows, params, None)
    wheels = {w.key: w for w in prepare_wheels(layout, windows, unusable_gratings(layout, passage.sensor_health),
                                               params)}
    frequency = {}
    for key in ((1, "left"), (2, "right")):
        hits = results[key].evidence["hits"]
        strongest = max((hits[i] for i in results[key].evidence["defect_hits"][0]), key=lambda h: h["peak_ue"])
        frequency[key], _ = hit_impact_frequencies_hz(wheels[key], strongest["t_s"], strongest["peak_ue_by_grating"],
                                                      params)
    assert frequency[(1, "left")] > 1.3 * frequency[(2, "right")]
    # and the kind model tells them apart
    assert [d.kind for d in results[(1, "left")].flat.defects] == ["fresh"]
    assert [d.kind for d in results[(2, "right")].flat.defects] == ["rounded"]


def _one_term(terms, name, value):
    return tuple(value if t == name else 0.0 for t in terms)


def test_the_kind_model_picks_the_relation_of_its_kind():
    """P(rounded) = expit(ln(f / f_ref)): a pulse above the reference frequency is called
    rounded here (a made-up model), and the rounded relation (d = 0.3 mm) holds; below, the
    fresh one (0.1 mm); without a measured frequency, the pooled relation and no kind."""
    params = FlatParams(depth_kind_weights=_one_term(KIND_TERMS, "ln f", 1.0),
                        depth_fresh_coefficients=_one_term(DEPTH_TERMS, "1", math.log(0.1)),
                        depth_rounded_coefficients=_one_term(DEPTH_TERMS, "1", math.log(0.3)))
    size = flat_size(20.0, 10.0, 70.0, params, impact_hz=2000.0, slope_hz=900.0)
    assert (size.kind, size.depth_mm, size.rounded_probability) == ("rounded", pytest.approx(0.3, rel=1e-12),
                                                                   pytest.approx(2 / 3, rel=1e-12))
    size = flat_size(20.0, 10.0, 70.0, params, impact_hz=500.0, slope_hz=900.0)
    assert (size.kind, size.depth_mm) == ("fresh", pytest.approx(0.1, rel=1e-12))
    pooled = flat_size(20.0, 10.0, 70.0, params, impact_hz=2000.0)
    assert (pooled.kind, pooled.rounded_probability) == (None, None)
    assert pooled.depth_mm == depth_mm(20.0, 10.0, 70.0, FlatParams(), impact_hz=2000.0)


def test_a_rounded_flat_of_the_same_depth_is_sqrt_2_longer():
    # d = L^2 / (16 R): 0.2 mm on a 0.92 m wheel is 4 sqrt(460 * 0.2) mm long
    assert flat_length_mm(0.2, 0.92, "rounded") == pytest.approx(4 * math.sqrt(460 * 0.2), rel=1e-12)
    assert flat_length_mm(0.2, 0.92, "rounded") / flat_length_mm(0.2, 0.92, "fresh") == pytest.approx(
        math.sqrt(2), rel=1e-3)
    assert flat_length_mm(0.2, 0.92, None) == flat_length_mm(0.2, 0.92, "fresh")


def test_a_kind_model_needs_one_weight_per_term():
    with pytest.raises(ValueError, match="depth_kind_weights: need 14"):
        FlatParams(depth_kind_weights=(1.0, 2.0), depth_fresh_coefficients=FlatParams().depth_pooled_coefficients,
                   depth_rounded_coefficients=FlatParams().depth_pooled_coefficients)
    with pytest.raises(ValueError, match="depth_rounded_coefficients: need 14"):
        FlatParams(depth_kind_weights=(0.0,) * 14, depth_fresh_coefficients=FlatParams().depth_pooled_coefficients,
                   depth_rounded_coefficients=(1.0,))


def test_a_configuration_recorded_before_the_sharpness_terms_keeps_its_depth_relation():
    recorded = FlatParams().model_dump(mode="json")
    for name in ("depth_frequency_coefficients", "depth_slope_frequency_coefficients", "depth_sleeper_coefficient"):
        del recorded[name]
    recorded.update(depth_coefficients=[-4.1672, 0.0061, 1.423], depth_quadratic_coefficients=[0.1236, -0.7835],
                    depth_speed_cubic_coefficient=0.111, depth_load_exponent=0.3432,
                    depth_load_speed_coefficient=-0.2471, depth_reference_load_kN=70.0)  # the relation of session 3
    del recorded["depth_kind_weights"], recorded["depth_fresh_coefficients"], recorded["depth_rounded_coefficients"]
    old = DetectorConfig.model_validate({"flat": recorded}).flat
    assert old.depth_kind_weights == ()  # it told no kinds, and does not now
    ln_a, ln_v, ln_p = math.log(20.0), math.log(10.0), math.log(35.0 / 70.0)
    by_hand = math.exp(-4.1672 + 0.0061 * ln_a + 0.1236 * ln_a ** 2 + 1.423 * ln_v - 0.7835 * ln_v ** 2
                       + 0.111 * ln_v ** 3 + (0.3432 - 0.2471 * ln_v) * ln_p)
    assert depth_mm(20.0, 10.0, 35.0, old, impact_hz=400.0, slope_hz=1600.0, sleeper_cosine=-1.0) == pytest.approx(
        by_hand, rel=1e-12)
    # a configuration recorded now round-trips with every term
    assert FlatParams.model_validate(FlatParams().model_dump(mode="json")) == FlatParams()
