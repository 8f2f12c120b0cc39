"""Wheel-rail contact forces: Hertz impacts of wheel flats and polygon force harmonics.

Flats (seed notes §4.4 b): the unsprung mass on a nonlinear Hertz spring rides over the
flat's irregularity while the rail answers through its driving-point impulse response
(convolution), stepped at the impulse-response rate.  Polygons (§4.4 a): a linear
receptance model, wheel + contact + track in series.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.signal import fftconvolve

from interrogator_sim.track import IMPULSE_DT_S

HERTZ_CONSTANT = 9.17e10  # N/m^1.5
EVENT_LEAD_S = 0.002
EVENT_TAIL_S = 0.025
CONVOLUTION_BLOCK = 64


def flat_irregularity_m(arc_m: np.ndarray, kind: str, depth_m: float, length_m: float,
                        radius_m: float) -> np.ndarray:
    """Drop of the wheel centre over a flat (radius deficit seen by the contact), m.

    Parameters
    ----------
    arc_m : ndarray
        Tread arc position from the flat's leading edge, m.
    kind : {"fresh", "rounded"}
        Fresh: rigid pivot about the edges, R - sqrt(R^2 - p^2).  Rounded: raised cosine.
    """
    inside = (arc_m >= 0) & (arc_m <= length_m)
    if kind == "fresh":
        p = np.minimum(arc_m, length_m - arc_m)
        drop = radius_m - np.sqrt(np.clip(radius_m**2 - p**2, 0, None))
    else:
        drop = depth_m / 2 * (1 - np.cos(2 * np.pi * arc_m / length_m))
    return np.where(inside, drop, 0.0)


@dataclass(frozen=True)
class ImpactForce:
    """Force deviation from the static wheel load during one flat hit.

    Attributes
    ----------
    t0_s : float
        Time of the first sample, s.
    delta_force_n : ndarray, shape (n,)
        P(t) - P0 at IMPULSE_DT_S spacing, N.
    peak_force_n, min_force_n : float
    contact_loss : bool
    """

    t0_s: float
    delta_force_n: np.ndarray
    peak_force_n: float
    min_force_n: float
    contact_loss: bool


@dataclass(frozen=True)
class FlatStrike:
    """One flat hit to simulate.

    Attributes
    ----------
    t_hit_s : float
        Time the flat's centre meets the rail, s.
    speed_mps : float
        Train speed during the hit (held constant over the ~30 ms event), m/s.
    static_load_n, unsprung_mass_kg, radius_m : float
        Wheel: static load (N), unsprung mass (kg), rolling radius (m).
    kind : {"fresh", "rounded"}
    depth_m, length_m : float
        The flat.
    track_impulse : ndarray, shape (n_k,)
        Rail displacement impulse response at the contact, m/(N s), at IMPULSE_DT_S, with
        ``track_impulse[0] == 0``.
    """

    t_hit_s: float
    speed_mps: float
    static_load_n: float
    unsprung_mass_kg: float
    radius_m: float
    kind: str
    depth_m: float
    length_m: float
    track_impulse: np.ndarray


def flat_impacts(strikes: Sequence[FlatStrike], gain: float = 1.0) -> list[ImpactForce]:
    """Simulate flat hits, each on its own (they are independent) but stepped together.

    Explicit stepping at IMPULSE_DT_S: the rail deflection under the contact comes from past
    force changes only (the impulse response is 0 at t = 0); within a block of
    CONVOLUTION_BLOCK steps it is summed step by step, older blocks' share is added by one
    FFT convolution per block.  Every hit has its own time axis from EVENT_LEAD_S before
    the flat meets the rail; all hits advance in the same numpy step, which costs about as
    much as stepping one.

    Parameters
    ----------
    strikes : sequence of FlatStrike
    gain : float
        Scale applied to the resulting force deviations (calibration knob).

    Returns
    -------
    list of ImpactForce, in the order of ``strikes``
    """
    if not strikes:
        return []
    dt = IMPULSE_DT_S
    half_s = np.array([s.length_m / 2 / s.speed_mps for s in strikes])
    t0 = np.array([s.t_hit_s for s in strikes]) - half_s - EVENT_LEAD_S
    lengths = np.ceil((2 * half_s + EVENT_LEAD_S + EVENT_TAIL_S) / dt).astype(int)
    n = int(lengths.max())
    since_lead = dt * np.arange(n) - EVENT_LEAD_S
    eta = np.stack([flat_irregularity_m(s.speed_mps * since_lead, s.kind, s.depth_m, s.length_m,
                                        s.radius_m) for s in strikes])
    n_kernel = max(len(s.track_impulse) for s in strikes)
    kernel = np.stack([np.pad(s.track_impulse, (0, n_kernel - len(s.track_impulse)))
                       for s in strikes]) * dt
    static = np.array([s.static_load_n for s in strikes])
    delta0 = (static / HERTZ_CONSTANT) ** (2 / 3)
    step_per_n = dt / np.array([s.unsprung_mass_kg for s in strikes])
    dforce = np.zeros((len(strikes), n))
    from_past_blocks = np.zeros((len(strikes), n))  # rail deflection due to finished blocks
    z = np.zeros(len(strikes))
    zd = np.zeros(len(strikes))
    for b0 in range(0, n, CONVOLUTION_BLOCK):
        b1 = min(b0 + CONVOLUTION_BLOCK, n)
        for i in range(b0, b1):
            w = from_past_blocks[:, i] + np.einsum("hk,hk->h", dforce[:, b0:i],
                                                   kernel[:, i - b0:0:-1])
            penetration = delta0 + z - w - eta[:, i]
            change = HERTZ_CONSTANT * np.maximum(penetration, 0.0) ** 1.5 - static
            dforce[:, i] = change
            zd -= change * step_per_n
            z += zd * dt
        later = fftconvolve(dforce[:, b0:b1], kernel, axes=1)[:, b1 - b0:n - b0]
        from_past_blocks[:, b1:b1 + later.shape[1]] += later
    forces = []
    for j, length in enumerate(lengths):
        d, p0 = dforce[j, :length], static[j]
        forces.append(ImpactForce(float(t0[j]), gain * d, float(p0 + gain * d.max()),
                                  float(max(p0 + gain * d.min(), 0.0)), bool((p0 + d).min() <= 0.0)))
    return forces


# Out-of-roundness every healthy wheel carries (seed polygon notes, "healthy background
# roughness": orders 1-3 at U(10, 20) dB re 1 um, random phases; thesis Fig. 4.5 shows
# measured EMU spectra dominated by order 1 but only graphically, so the range is assumed).
HEALTHY_LOW_ORDERS = (1, 2, 3)
HEALTHY_LOW_ORDER_DB = (10.0, 20.0)


def healthy_low_orders(rng: np.random.Generator) -> list[tuple[int, float, float]]:
    """Orders 1-3 of a healthy tread: (order, level dB re 1 um, phase deg), drawn from ``rng``."""
    levels = rng.uniform(*HEALTHY_LOW_ORDER_DB, len(HEALTHY_LOW_ORDERS))
    phases = rng.uniform(0, 360, len(HEALTHY_LOW_ORDERS))
    return [(n, round(float(level), 1), round(float(phase), 1) % 360)
            for n, level, phase in zip(HEALTHY_LOW_ORDERS, levels, phases)]


def polygon_amplitude_um(level_db: float) -> float:
    """Amplitude a (um) of a single harmonic of RMS level L dB re 1 um: a = sqrt(2) 10^(L/20)."""
    return math.sqrt(2.0) * 10 ** (level_db / 20)


def polygon_level_db(amplitude_um: float) -> float:
    """Inverse of :func:`polygon_amplitude_um`."""
    return 20 * math.log10(amplitude_um / math.sqrt(2.0))


class PolygonForceModel:
    """Force per unit radius deviation, H(f) = 1 / (alpha_wheel + alpha_track + 1/k_H).

    Parameters
    ----------
    freq_hz : ndarray, shape (n_f,)
        Uniform frequency grid of the track receptance, Hz.
    track_receptance : ndarray of complex, shape (n_f,)
        Bay-averaged driving-point receptance of the rail, m/N.
    unsprung_mass_kg, static_load_n : float
        The wheel's unsprung mass and static load (linearised Hertz stiffness).
    """

    def __init__(self, freq_hz: np.ndarray, track_receptance: np.ndarray,
                 unsprung_mass_kg: float, static_load_n: float):
        self._freq = freq_hz
        omega = 2 * np.pi * np.maximum(freq_hz, 1e-3)
        contact_stiffness = 1.5 * HERTZ_CONSTANT ** (2 / 3) * static_load_n ** (1 / 3)
        self._h = 1 / (-1 / (unsprung_mass_kg * omega**2) + track_receptance + 1 / contact_stiffness)

    def force_per_m(self, freq_hz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Real and imaginary part of H (N per m of radius deviation) at any-shaped frequencies."""
        return (np.interp(freq_hz, self._freq, self._h.real),
                np.interp(freq_hz, self._freq, self._h.imag))
