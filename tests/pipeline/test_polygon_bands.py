"""Order bands and the polygonisation index against closed forms."""

import numpy as np
import pytest
from scipy.special import sici

from pipeline.polygon.bands import band_rms, order_band_edges_hz, polygonisation_index

SPEED = 20 / 3.6
DIAMETER = 0.92
RATE = 1000.0
ORDERS = np.arange(1, 41)


def _rectangular_tone_fraction(bandwidth_hz: float, duration_s: float) -> float:
    """Share of a rectangular-windowed tone's power within +-bandwidth/2 of the tone:
    integral of sinc^2 over [-a, a], a = B T / 2."""
    a = bandwidth_hz * duration_s / 2
    return (2 / np.pi) * (sici(2 * np.pi * a)[0] - np.sin(np.pi * a) ** 2 / (np.pi * a))


def test_band_edges_tile_the_axis_around_v_h_over_pi_d():
    edges = order_band_edges_hz(ORDERS, SPEED, DIAMETER)
    revolution_hz = SPEED / (np.pi * DIAMETER)
    np.testing.assert_allclose(edges.mean(axis=1), ORDERS * revolution_hz)
    np.testing.assert_allclose(edges[:, 1] - edges[:, 0], revolution_hz)
    np.testing.assert_array_equal(edges[1:, 0], edges[:-1, 1])
    # Thesis line 7478: the 40th order at 60 km/h on a 0.915 m wheel is at 231.9 Hz.
    assert order_band_edges_hz(np.array([40]), 60 / 3.6, 0.915).mean() == pytest.approx(231.9, abs=0.05)


@pytest.mark.parametrize("bad", [(0.0, 0.92), (-1.0, 0.92), (float("nan"), 0.92), (5.0, 0.0)])
def test_band_edges_refuse_unusable_speed_or_diameter(bad):
    with pytest.raises(ValueError, match="speed_mps|diameter_m"):
        order_band_edges_hz(ORDERS, *bad)


@pytest.mark.parametrize("order", [5, 20, 30])
@pytest.mark.parametrize("phase", [0.0, 1.0])
def test_pi_of_a_tone_at_band_centre_matches_the_closed_form(order, phase):
    n = int(2.5 / SPEED * RATE) + 1
    t = np.arange(n) / RATE
    amplitude = 3.0
    tone = amplitude * np.cos(2 * np.pi * order * SPEED / (np.pi * DIAMETER) * t + phase)
    edges = order_band_edges_hz(ORDERS, SPEED, DIAMETER)
    pi = polygonisation_index(tone, RATE, edges, amplitude, dft_pad=8, taper_fraction=0.0)
    expected = np.sqrt(_rectangular_tone_fraction(SPEED / (np.pi * DIAMETER), n / RATE) / 2)
    assert pi[order - 1] == pytest.approx(expected, rel=0.02)
    assert np.argmax(pi) == order - 1
    # Parseval: the bands hold all of the tone's power, A^2 / 2, bar what lies below order 1 or above order 40.
    assert np.sum(pi ** 2) == pytest.approx(0.5, rel=0.03)


def test_unpadded_dft_can_leave_a_band_empty_and_padding_fills_it():
    n = int(2.5 / SPEED * RATE) + 1
    tone = np.cos(2 * np.pi * 20 * SPEED / (np.pi * DIAMETER) * np.arange(n) / RATE)
    edges = order_band_edges_hz(ORDERS, SPEED, DIAMETER)
    unpadded = polygonisation_index(tone, RATE, edges, 1.0, dft_pad=1, taper_fraction=0.0)
    padded = polygonisation_index(tone, RATE, edges, 1.0, dft_pad=8, taper_fraction=0.0)
    assert unpadded[18] == 0.0  # a band narrower than one bin holds no bin at all
    assert padded[18] > 0.3 * padded[19]


def test_a_tone_just_inside_a_band_edge_belongs_to_that_band():
    duration = 20.0  # long enough that the tone's leakage is negligible
    n = int(duration * RATE)
    edges = order_band_edges_hz(ORDERS, SPEED, DIAMETER)
    lower_edge = edges[19, 0]
    revolution_hz = SPEED / (np.pi * DIAMETER)
    tone = np.cos(2 * np.pi * (lower_edge + 0.1 * revolution_hz) * np.arange(n) / RATE)
    rms = band_rms(tone[:, None], RATE, edges, dft_pad=4)[:, 0]
    assert np.argmax(rms) == 19
    assert rms[19] == pytest.approx(np.sqrt(0.5), rel=0.05)


def test_taper_keeps_the_pi_of_a_long_tone():
    n = int(20.0 * RATE)
    tone = np.cos(2 * np.pi * 20 * SPEED / (np.pi * DIAMETER) * np.arange(n) / RATE)
    edges = order_band_edges_hz(ORDERS, SPEED, DIAMETER)
    pi = polygonisation_index(tone, RATE, edges, 1.0, dft_pad=4, taper_fraction=0.25)
    assert pi[19] == pytest.approx(np.sqrt(0.5), rel=0.02)
