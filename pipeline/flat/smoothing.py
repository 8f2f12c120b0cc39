"""Repeated Savitzky-Golay smoothing as one linear filter (thesis Eqs. 5.1-5.2).

The thesis smooths each strain record m times with the 5-point quadratic Savitzky-Golay
filter and subtracts the result.  m passes of one linear shift-invariant filter are the
filter H(w)^m, so the whole cascade costs one FFT pair however large m is:

    H(w) = (17 + 24 cos w - 6 cos 2w) / 35,      w in rad/sample.

Near w = 0, H(w) = 1 - 3 w^4 / 35 + O(w^6), so H^m ~ exp(-3 m w^4 / 35): a smooth low-pass
whose half-gain frequency is w_half = (35 ln 2 / (3 m))^(1/4).  The thesis's fixed m = 500
at 5 kHz puts w_half at 285 Hz, i.e. it keeps only content above 285 Hz in the residual;
a rounded flat hit of length L lasts L / v (13.6 ms for 38 mm at 10 km/h, content near
70 Hz) and is mostly removed at low speed.  :func:`passes_for_wavelength` instead fixes the
cut-off in *space*: the round-wheel response and the flat's hit are both shapes along the
rail (influence line ~1 m, flat 15-50 mm) that a passing wheel turns into time at speed v,
so a cut-off at f = v / lambda_c keeps the same part of both at every speed.

The detector's lambda_c = 0.25 m (``FlatParams.cutoff_wavelength_m``) lies between the two
scales: the influence line's main lobe is ~1.1 m between zero crossings, a flat and its
impact pulse span 15-50 mm of rolling.  It gives m = 2.1e8 passes (11 Hz) at 10 km/h and
3.4e5 passes (56 Hz) at 50 km/h, both at 5 kHz: the residual keeps nearly all of a flat's
hit at every speed, and the part of the round-wheel response the high-pass lets through
(the kink under the wheel) is the same shape along the rail for every wheel and is removed
by the fused ideal response (:mod:`pipeline.flat.normalise`).
"""

from __future__ import annotations

import functools
import math

import numpy as np
import scipy.fft

SG5_QUADRATIC_KERNEL = np.array([-3.0, 12.0, 17.0, 12.0, -3.0]) / 35.0
"""5-point quadratic (and cubic) Savitzky-Golay smoothing weights (Savitzky and Golay 1964)."""

_HALF_GAIN_CONSTANT = float(35.0 * np.log(2.0) / 3.0)  # a plain float: the scalar helpers run per wheel


def savgol_response(omega: np.ndarray) -> np.ndarray:
    """Frequency response of one 5-point quadratic S-G pass.

    Parameters
    ----------
    omega : ndarray
        Angular frequency in rad/sample, any shape.

    Returns
    -------
    ndarray
        Real gain H(omega), same shape (the kernel is symmetric, so the phase is zero).
    """
    return (17.0 + 24.0 * np.cos(omega) - 6.0 * np.cos(2.0 * omega)) / 35.0


def half_gain_frequency_hz(passes: int, rate_hz: float) -> float:
    """Frequency (Hz) where H^passes falls to one half (quartic approximation of H)."""
    if passes < 1:
        raise ValueError(f"passes must be >= 1, got {passes}")
    omega = (_HALF_GAIN_CONSTANT / passes) ** 0.25
    return float(omega * rate_hz / (2.0 * np.pi))


def passes_for_cutoff(cutoff_hz: float, rate_hz: float) -> int:
    """Number of S-G passes m whose cascade H^m has its half gain at ``cutoff_hz``.

    Inverts w_half = (35 ln 2 / (3 m))^(1/4); at least one pass.
    """
    if not cutoff_hz > 0 or not rate_hz > 0:
        raise ValueError(f"cutoff_hz and rate_hz must be > 0, got {cutoff_hz}, {rate_hz}")
    omega = 2.0 * np.pi * cutoff_hz / rate_hz
    if omega >= np.pi:
        raise ValueError(f"cut-off {cutoff_hz} Hz is above the Nyquist frequency of {rate_hz} Hz")
    return max(1, int(round(_HALF_GAIN_CONSTANT / omega**4)))


def passes_for_wavelength(speed_mps: float, rate_hz: float, cutoff_wavelength_m: float) -> int:
    """S-G passes that put the half-gain at spatial wavelength ``cutoff_wavelength_m``.

    A wheel at ``speed_mps`` turns a rail-position wavelength lambda into the frequency
    v / lambda; this keeps the high-pass cut-off fixed along the rail.
    """
    if not speed_mps > 0:
        raise ValueError(f"speed must be > 0 m/s, got {speed_mps}")
    return passes_for_cutoff(speed_mps / cutoff_wavelength_m, rate_hz)


def repeated_savgol_periodic(signal: np.ndarray, passes, axis: int = 0) -> np.ndarray:
    """``passes`` circular 5-point quadratic S-G passes in one FFT pair.

    Equals ``passes`` iterations of ``scipy.signal.savgol_filter(x, 5, 2, mode='wrap')``
    along ``axis`` up to rounding.

    Parameters
    ----------
    signal : ndarray
        Real samples, any shape; filtered along ``axis`` (length n >= 5).
    passes : int or ndarray of int, shape (signal.shape[-1],)
        Number of passes m >= 1; an array gives each column (last axis, ``axis`` 0 of a
        2-D signal) its own, the same numbers as filtering that column alone.
    axis : int
        Time axis.

    Returns
    -------
    ndarray
        Smoothed samples, same shape as ``signal``.
    """
    x = np.asarray(signal, dtype=float)
    n = x.shape[axis]
    if n < 5:
        raise ValueError(f"need at least 5 samples along axis {axis}, got {n}")
    if np.ndim(passes):
        if x.ndim != 2 or axis != 0 or np.shape(passes) != x.shape[1:]:
            raise ValueError(f"passes per column need a 2-D signal filtered along axis 0 and one count per "
                             f"column; got signal shape {x.shape}, axis {axis}, passes shape {np.shape(passes)}")
        passes = np.asarray(passes)
        # Runs of columns with the same passes (a wheel's gratings): each run's spectrum is
        # scaled in place by its one gain, no (columns, frequencies) table of gains.
        starts = np.flatnonzero(np.diff(passes, prepend=passes[:1] - 1)).tolist()
        runs = [(slice(a, b), _cascade_gain(n, _checked_passes(m)))
                for a, b, m in zip(starts, starts[1:] + [passes.size], passes[starts].tolist())]
    else:
        runs = [(Ellipsis, _cascade_gain(n, _checked_passes(passes)))]
    # Transformed along the last axis of a view with the time axis last: for a Fortran-ordered
    # stack (each column contiguous) the spectrum is then contiguous per column too, and the
    # inverse FFT reads it without strides (1.5x faster on a 10 km/h stack); the same numbers.
    spectrum = scipy.fft.rfft(np.moveaxis(x, axis, -1), axis=-1)
    for columns, gain in runs:
        spectrum[columns] *= gain
    # Not overwrite_x: in place it measured up to twice as slow on a wheel stack.
    return np.moveaxis(scipy.fft.irfft(spectrum, n=n, axis=-1), -1, axis)


def _checked_passes(passes: int) -> int:
    if passes < 1:
        raise ValueError(f"passes must be >= 1, got {passes}")
    return int(passes)


@functools.lru_cache(maxsize=256)
def _cascade_gain(n: int, passes: int) -> np.ndarray:
    """Gain H^passes on the n-point rfft frequencies, shape (n // 2 + 1,); read-only.

    Cached: the wheels of a passage share a few (length, passes) pairs.
    """
    omega = 2.0 * np.pi * np.arange(n // 2 + 1) / n
    response = savgol_response(omega)
    # |H| <= 1 exactly; clip the rounding above 1 at w ~ 0 that huge m would blow up.
    gain = np.sign(response) ** (passes % 2) * np.power(np.minimum(np.abs(response), 1.0), passes)
    gain.setflags(write=False)
    return gain


def impulse_response_half_length(passes: int) -> int:
    """Samples on each side beyond which the impulse response of H^passes has died out.

    H^m has half gain at w_half; all but 1.3 % of its impulse response's absolute sum lies
    within 6 / w_half (0.3 % beyond 8 / w_half).
    """
    omega_half = (_HALF_GAIN_CONSTANT / max(passes, 1)) ** 0.25
    return math.ceil(6.0 / omega_half) + 2
