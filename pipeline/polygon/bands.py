"""Polygon order bands and the polygonisation index (thesis Eq. 5.20-5.25).

Order ``h`` of a wheel of diameter ``D`` rolling at speed ``v`` excites
``f(h) = v h / (pi D)``; its band is ``[(h - 0.5), (h + 0.5)) v / (pi D)``, so the bands of
consecutive orders tile the frequency axis.  The polygonisation index of a window is the
RMS of the window band-passed to that band, divided by the window's quasi-static peak.
"""

from __future__ import annotations

import numpy as np
from scipy.fft import next_fast_len, rfft
from scipy.signal.windows import tukey


def order_band_edges_hz(orders: np.ndarray, speed_mps: float, diameter_m: float) -> np.ndarray:
    """Lower and upper band edge of every order.

    Parameters
    ----------
    orders : array of int, shape (n_orders,)
        Polygon orders (harmonics per wheel revolution), >= 1.
    speed_mps : float
        Train speed, m/s, > 0.
    diameter_m : float
        Wheel rolling diameter, m, > 0.

    Returns
    -------
    ndarray, shape (n_orders, 2)
        ``[f_lower, f_upper)`` of each order's band in Hz.
    """
    if not (np.isfinite(speed_mps) and speed_mps > 0):
        raise ValueError(f"speed_mps must be positive, got {speed_mps}")
    if not (np.isfinite(diameter_m) and diameter_m > 0):
        raise ValueError(f"diameter_m must be positive, got {diameter_m}")
    orders = np.asarray(orders, dtype=float)
    revolution_hz = speed_mps / (np.pi * diameter_m)
    return np.stack([(orders - 0.5) * revolution_hz, (orders + 0.5) * revolution_hz], axis=-1)


def band_rms(signals: np.ndarray, rate_hz: float, band_edges_hz: np.ndarray, dft_pad: int) -> np.ndarray:
    """RMS of each signal band-passed to each band, by an ideal DFT filter.

    The window is zero-padded to ``dft_pad`` times its length before the DFT so that a band
    narrower than one bin of the unpadded window still holds several bins.  The RMS is taken
    over the ``n`` samples of the original window (Parseval on the padded transform), so a
    tone of amplitude ``A`` that falls wholly in a band gives ``A / sqrt(2)``.

    Parameters
    ----------
    signals : ndarray, shape (n, n_channels)
        Equally spaced samples (in time, or in travel with ``rate_hz`` in samples per m).
    rate_hz : float
        Sample rate, Hz (or 1/m).
    band_edges_hz : ndarray, shape (n_bands, 2) or (n_channels, n_bands, 2)
        ``[f_lower, f_upper)`` per band, shared or per channel; a DFT bin at ``f`` belongs
        to a band if ``f_lower <= f < f_upper``.
    dft_pad : int
        Zero-padding factor, >= 1.

    Returns
    -------
    ndarray, shape (n_bands, n_channels)
        Band RMS in the unit of ``signals``; NaN for a channel holding NaN.
    """
    n, n_channels = signals.shape
    n_fft = next_fast_len(dft_pad * n, real=True)
    power = np.abs(rfft(signals, n=n_fft, axis=0)) ** 2
    # One-sided spectrum: every bin except DC and Nyquist stands for two bins of the full DFT.
    power[1:(n_fft + 1) // 2] *= 2.0
    cumulative = np.concatenate([np.zeros((1, n_channels)), np.cumsum(power, axis=0)])
    edges = np.broadcast_to(np.asarray(band_edges_hz), (n_channels,) + np.shape(band_edges_hz)[-2:])
    bin_of = np.clip(np.ceil(edges * n_fft / rate_hz).astype(int), 0, power.shape[0])  # (n_ch, n_bands, 2)
    column = np.arange(n_channels)[:, None]
    energy = cumulative[bin_of[..., 1], column] - cumulative[bin_of[..., 0], column]
    return np.sqrt(np.maximum(energy, 0.0) / (n * n_fft)).T


def polygonisation_index(residual_ue: np.ndarray, rate_hz: float, band_edges_hz: np.ndarray,
                         quasi_static_peak_ue: float | np.ndarray, dft_pad: int,
                         taper_fraction: float) -> np.ndarray:
    """PI of windows for each band (thesis Eq. 5.25): band RMS over quasi-static peak.

    Parameters
    ----------
    residual_ue : ndarray, shape (n,) or (n, n_windows)
        Dynamic response of the window(s) (quasi-static part removed), microstrain.
    rate_hz : float
        Sample rate, Hz (or samples per m for windows in travel).
    band_edges_hz : ndarray, shape (n_bands, 2) or (n_windows, n_bands, 2)
        Band edges from :func:`order_band_edges_hz` (or :func:`order_band_edges_per_m`).
    quasi_static_peak_ue : float or ndarray of shape (n_windows,)
        Peak of each window's quasi-static response, microstrain, > 0.
    dft_pad : int
        Zero-padding factor.
    taper_fraction : float
        Fraction of the window cosine-tapered at each end (0 = rectangular); the RMS is
        divided by the taper's RMS so a tone keeps its PI.

    Returns
    -------
    ndarray, shape (n_bands,) or (n_bands, n_windows)
        Dimensionless PI.
    """
    residual = np.asarray(residual_ue, dtype=float)
    single = residual.ndim == 1
    stack = residual[:, None] if single else residual
    n = stack.shape[0]
    taper = tukey(n, alpha=2 * taper_fraction) if taper_fraction > 0 else np.ones(n)
    rms = band_rms(stack * taper[:, None], rate_hz, band_edges_hz, dft_pad)
    pi = rms / (np.sqrt(np.mean(taper ** 2)) * np.asarray(quasi_static_peak_ue, dtype=float))
    return pi[:, 0] if single else pi


def order_band_edges_per_m(orders: np.ndarray, diameter_m: float | np.ndarray) -> np.ndarray:
    """Order bands in travel: ``[(h - 0.5), (h + 0.5)) / (pi D)`` cycles per m of travel.

    Parameters
    ----------
    orders : array of int, shape (n_orders,)
    diameter_m : float or ndarray of shape (n_wheels,)
        Rolling diameter(s), m, > 0.

    Returns
    -------
    ndarray, shape (n_orders, 2) or (n_wheels, n_orders, 2)
    """
    diameter = np.asarray(diameter_m, dtype=float)
    if not (np.isfinite(diameter).all() and (diameter > 0).all()):
        raise ValueError(f"diameter_m must be positive, got {diameter_m}")
    orders = np.asarray(orders, dtype=float)
    per_m = 1.0 / (np.pi * diameter[..., None, None])
    return np.stack([orders - 0.5, orders + 0.5], axis=-1) * per_m
