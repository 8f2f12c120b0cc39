"""Wheel-force reconstruction, position grid, calibration lookup and the level rule, on
hand-made arrays with closed-form answers."""

import numpy as np
import pytest

from pipeline.polygon.alignment import WheelTrack
from pipeline.polygon.calibration import LevelCalibration
from pipeline.polygon.decision import ForceEvidence, decide, excess_level_db, flag_levels
from pipeline.polygon.force import dynamic_force_fraction
from pipeline.polygon.grid import position_grid, resample_group
from pipeline.polygon.quasi_static import ChannelFit, analysis_window, fit_channels
from pipeline.polygon.robust import robust_columns

BETA = 1.394  # 1/m, rail-on-foundation wavenumber of the notes' track
GRATINGS = np.arange(21) * 0.15
DIAMETER = 0.92


def _bending_line(xi: np.ndarray) -> np.ndarray:
    """Unit-peak rail-foot bending influence line of a beam on elastic foundation."""
    u = BETA * np.abs(xi)
    return np.exp(-u) * (np.cos(u) - np.sin(u))


def _fits(x: np.ndarray, force_fraction: np.ndarray, mate_fraction: np.ndarray, half_window: float):
    """Per grating: the quasi-static response of one wheel and the dynamic residual of it and
    its bogie mate 2.5 m ahead, as the round-wheel fit would leave them."""
    fits = []
    for x_s in GRATINGS:
        window = analysis_window(x, x_s, half_window)
        xi = x[window] - x_s
        own, mate = 150.0 * _bending_line(xi), 150.0 * _bending_line(xi + 2.5)
        residual = force_fraction[None, window] * own + mate_fraction[None, window] * mate
        fits.append(ChannelFit(window, residual, own[None], np.array([150.0])))
    return fits


def test_force_of_a_polygon_is_recovered_along_the_array_without_sidebands():
    x = position_grid(-1.2, 4.2, 0.005)
    order = 20
    wavenumber = order / (np.pi * DIAMETER)
    force = 0.02 * np.cos(2 * np.pi * wavenumber * x + 0.3)
    mate = 0.02 * np.cos(2 * np.pi * 19 / (np.pi * DIAMETER) * x)
    span = analysis_window(x, 1.5, 1.65)
    alone, coverage = dynamic_force_fraction(_fits(x, force, 0 * mate, 1.0), GRATINGS, x, 0.5, span, 0.15, 0.8)
    np.testing.assert_allclose(alone[0], force[span], atol=1e-12)
    assert coverage[0] == 1.0
    # The bogie mate's polygon leaks in only through the tail of the influence line (-8 %).
    with_mate, _ = dynamic_force_fraction(_fits(x, force, mate, 1.0), GRATINGS, x, 0.5, span, 0.15, 0.8)
    np.testing.assert_allclose(with_mate[0], force[span], atol=0.02 * 0.1)


def test_a_lost_end_grating_shortens_the_record_instead_of_losing_the_wheel():
    x = position_grid(-1.2, 4.2, 0.005)
    force = 0.02 * np.cos(2 * np.pi * 20 / (np.pi * DIAMETER) * x)
    fits = _fits(x, force, np.zeros_like(x), 1.0)
    fits[0] = ChannelFit(fits[0].window, np.full_like(fits[0].residual_ue, np.nan), fits[0].quasi_static_ue,
                         fits[0].peak_ue)
    span = analysis_window(x, 1.5, 1.65)
    estimate, coverage = dynamic_force_fraction(fits, GRATINGS, x, 0.5, span, 0.15, 0.8)
    assert 0.8 <= coverage[0] < 1.0
    measured = estimate[0] != 0
    np.testing.assert_allclose(estimate[0][measured], force[span][measured], atol=1e-12)
    assert not measured[0]  # the start of the span, next to the lost grating


def test_a_wheel_with_lost_gratings_everywhere_has_no_force():
    x = position_grid(-1.2, 4.2, 0.005)
    fits = _fits(x, np.zeros_like(x), np.zeros_like(x), 1.0)
    lost = [ChannelFit(f.window, np.full_like(f.residual_ue, np.nan), f.quasi_static_ue, f.peak_ue)
            if 6 <= i <= 12 else f for i, f in enumerate(fits)]
    estimate, coverage = dynamic_force_fraction(lost, GRATINGS, x, 0.5, analysis_window(x, 1.5, 1.65), 0.15, 0.8)
    assert np.isnan(estimate).all() and coverage[0] < 0.8


def test_round_wheel_fit_removes_load_shift_and_offset():
    x = position_grid(-1.0, 1.0, 0.005)
    loads = np.array([140.0, 150.0, 160.0, 155.0, 145.0])
    shifts = np.array([0.0, 0.001, -0.001, 0.0005, -0.0005])  # m; a shift of the cusp is fitted by T'

    signal = loads[:, None] * _bending_line(x[None] - shifts[:, None]) + 2.0
    fit = fit_channels([signal], x, [0.0], 1.0, [list(range(5))], min_template_wheels=4)[0]
    assert np.abs(fit.residual_ue).max() < 1.0  # of ~150 ue peaks
    np.testing.assert_allclose(fit.peak_ue, loads, rtol=0.02)
    too_few = fit_channels([signal], x, [0.0], 1.0, [[0, 1, 2]], min_template_wheels=4)[0]
    assert np.isnan(too_few.peak_ue).all()


def test_resampling_puts_each_sample_at_the_wheel_position():
    rate, speed = 5000.0, 20 / 3.6
    t = np.arange(10000) / rate
    tracks = [WheelTrack(t_ref_s=1.0, x_ref_m=1.5, speed_mps=speed, sign=1.0, source="test"),
              WheelTrack(t_ref_s=1.0, x_ref_m=1.5, speed_mps=speed, sign=-1.0, source="test")]
    # A grating whose strain is the wheel's travel since t = 1 s reads back x - 1.5 (or 1.5 - x).
    travel = speed * (t - 1.0)
    strain = np.column_stack([travel, np.full_like(travel, np.nan)])  # grating B is not to be used
    x = position_grid(0.0, 3.0, 0.01)
    out = resample_group(x, tracks, np.zeros(2), rate, [strain, strain])
    np.testing.assert_allclose(out[0, :, 0], x - 1.5, atol=1e-9)
    np.testing.assert_allclose(out[1, :, 0], 1.5 - x, atol=1e-9)
    assert np.isnan(out[:, :, 1]).all()
    short = resample_group(np.array([-9.0, 1.5]), tracks[:1], np.zeros(1), rate, [strain])
    assert np.isnan(short[0, 0, 0]) and short[0, 1, 0] == pytest.approx(0.0, abs=1e-9)  # outside the window


def test_gains_follow_frequency_pooled_over_speeds_and_are_nan_outside():
    calibration = LevelCalibration(version="test", speeds_kmh=[10.0, 40.0], orders=[4, 8],
                                   log10_gain={"wheel_force": [[-4.0, -3.0], [-2.0, None]]})
    gains = calibration.gains("wheel_force", np.array([20.0, 5.0, 40.0]), 8)
    assert gains.shape == (3, 8)
    # Order 8 at 20 km/h is the frequency of order 4 at 40 km/h; order 4 at 20 km/h that of 8 at 10.
    assert gains[0, 7] == pytest.approx(10 ** -2.0)
    assert gains[0, 3] == pytest.approx(10 ** -3.0)
    assert gains[0, 5] == pytest.approx(10 ** (-3.0 + np.log(6 / 4) / np.log(2)))  # linear in log f
    assert np.isnan(gains[1, :7]).all()  # below the lowest calibrated frequency
    assert np.isnan(gains[2, 4:]).all()  # above the highest
    # A larger wheel turns slower: the same order and speed is a lower frequency.
    assert calibration.gains("wheel_force", np.array([20.0]), 8, 0.92 * 2)[0, 7] == pytest.approx(10 ** -3.0)
    assert np.isnan(calibration.gains("rosette", np.array([20.0]), 8)).all()


def test_level_rule_flags_a_polygon_and_names_its_order_and_level():
    orders = np.arange(1, 41)
    mu = np.full(40, -3.0)  # healthy PI 1e-3 at every order
    gain = np.full(40, 1e-3)  # PI per um RMS
    pi = np.full(40, 1e-3)
    pi[19] = np.sqrt(1e-3 ** 2 + (1e-3 * 10 ** (18 / 20)) ** 2)  # 18 dB at order 20
    pi[24] = 2.0e-3  # twice the healthy PI: 5 dB of excess, below both thresholds
    pi[1] = 1e-1  # order 2 is never judged
    log_pi = np.log10(pi)
    level = excess_level_db(log_pi, mu, gain)
    assert level[19] == pytest.approx(18.0)
    assert np.isnan(level[0])  # no excess
    flags = flag_levels(log_pi, mu, level, orders, min_order=4, min_level_db=14.0, ratio_threshold=2.5)
    assert np.flatnonzero(flags).tolist() == [19]
    decision = decide(ForceEvidence("wheel_force/south", log_pi, mu, np.full(40, 0.1), level, flags), 4, 40)
    assert decision.detected and decision.order == 20 and decision.level_db == pytest.approx(18.0)
    assert decide(None, 4, 40).uncovered_orders == list(range(4, 41))


def test_robust_columns_match_nanmedian_and_mad():
    rng = np.random.default_rng(3)
    values = rng.normal(size=(31, 40))
    values[rng.random(values.shape) < 0.3] = np.nan
    values[:, 5] = np.nan  # an order nobody could judge
    median, spread, count = robust_columns(values)
    with np.errstate(all="ignore"), pytest.warns(RuntimeWarning):
        expected = np.nanmedian(values, axis=0)
        expected_spread = 1.4826 * np.nanmedian(np.abs(values - expected), axis=0)
    np.testing.assert_allclose(median, expected, equal_nan=True)
    np.testing.assert_allclose(spread, expected_spread, equal_nan=True)
    assert count[5] == 0 and np.isnan(median[5])
