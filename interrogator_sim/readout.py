"""FBG read-out: strain to Bragg wavelength, temperature offset and drift, noise, faults.

Random parts are drawn per whole second of each group's clock from generators keyed by
(seed, group, second), so the output does not depend on how the stream is cut into blocks.
"""

from __future__ import annotations

import numpy as np

from interrogator_sim.scenario import FaultSpec, ReadoutSpec

DRIFT_PERIODS_S = (1200.0, 420.0, 150.0)  # slow temperature swings, minutes
DRIFT_STEP_S = 0.01


def quantise_nm(wavelength_nm: np.ndarray) -> np.ndarray:
    """Round to 0.01 pm exactly as the MCAP int storage does."""
    return np.round(wavelength_nm * 1e5) / 1e5


class Readout:
    """Turns strain of one sampling group into interrogator wavelengths.

    Parameters
    ----------
    seed : int
    group_index : int
        Position of the group in the layout (keys its random streams).
    rate_hz : float
    lambda0_nm, k_pm_per_ue : ndarray, shape (n_sensors,)
    sensor_ids : list of str
    readout, faults : ReadoutSpec, FaultSpec
    """

    def __init__(self, seed: int, group_index: int, rate_hz: float, lambda0_nm: np.ndarray,
                 k_pm_per_ue: np.ndarray, sensor_ids: list[str], readout: ReadoutSpec,
                 faults: FaultSpec):
        self._seed, self._group, self._rate = seed, group_index, rate_hz
        self._spec, self._faults = readout, faults
        self.k_pm_per_ue = k_pm_per_ue
        n = len(sensor_ids)
        rng = np.random.default_rng([seed, group_index, 0xFB6])
        self.reference_nm = lambda0_nm + rng.uniform(-1, 1, n) * readout.temperature_offset_pm * 1e-3
        self._phase_common = np.random.default_rng([seed, 0xC0]).uniform(0, 2 * np.pi,
                                                                          len(DRIFT_PERIODS_S))
        self._phase_own = rng.uniform(0, 2 * np.pi, (n, len(DRIFT_PERIODS_S)))
        self._dead = np.isin(sensor_ids, faults.dead_sensors)
        self._stuck = np.isin(sensor_ids, faults.stuck_sensors)
        self._n = n
        self._cached_second: tuple[int, np.ndarray, np.ndarray] | None = None

    def drift_pm(self, t_s: np.ndarray) -> np.ndarray:
        """Common-mode plus per-grating slow drift, pm, shape (len(t_s), n_sensors).

        Evaluated every DRIFT_STEP_S and interpolated linearly: it changes over minutes.
        """
        pos = np.asarray(t_s) / DRIFT_STEP_S
        i = np.floor(pos).astype(np.int64)
        frac = (pos - i)[:, None]
        knots = np.arange(i.min(), i.max() + 2) * DRIFT_STEP_S
        w = 2 * np.pi / np.asarray(DRIFT_PERIODS_S)
        common = np.sin(np.outer(knots, w) + self._phase_common).sum(1) / len(w)
        own = np.sin(knots[:, None, None] * w + self._phase_own[None]).sum(2) / len(w)
        at_knots = self._spec.drift_common_pm * common[:, None] + self._spec.drift_per_grating_pm * own
        j = i - i.min()
        return at_knots[j] * (1 - frac) + at_knots[j + 1] * frac

    def _random_part(self, first: int, count: int) -> tuple[np.ndarray, np.ndarray]:
        """Noise (pm) and lost-peak mask for samples [first, first + count)."""
        per_second = int(round(self._rate))
        noise, lost = [], []
        for sec in range(first // per_second, (first + count - 1) // per_second + 1):
            n, lost_s = self._second(sec, per_second)
            noise.append(n)
            lost.append(lost_s)
        start = first % per_second
        return (np.concatenate(noise)[start:start + count],
                np.concatenate(lost)[start:start + count])

    def _second(self, sec: int, per_second: int) -> tuple[np.ndarray, np.ndarray]:
        if self._cached_second is None or self._cached_second[0] != sec:
            rng = np.random.default_rng([self._seed, self._group, sec, 0x5A])
            n = rng.standard_normal((per_second, self._n)) * self._spec.noise_pm
            f = self._faults
            if f.spikes_per_s:
                hit = rng.random((per_second, self._n)) < f.spikes_per_s / self._rate
                n += hit * rng.choice([-1.0, 1.0], (per_second, self._n)) * f.spike_pm
            lost_s = (rng.random((per_second, self._n)) < f.lost_peak_fraction
                      if f.lost_peak_fraction else np.zeros((per_second, self._n), dtype=bool))
            self._cached_second = (sec, n, lost_s)
        return self._cached_second[1], self._cached_second[2]

    def wavelengths(self, first_sample: int, strain_ue: np.ndarray) -> np.ndarray:
        """Wavelengths (nm) for samples starting at ``first_sample``.

        Parameters
        ----------
        first_sample : int
        strain_ue : ndarray, shape (n, n_sensors)
            Sample-averaged strain, microstrain.

        Returns
        -------
        ndarray, shape (n, n_sensors), float64, quantised, NaN where a peak was lost.
        """
        n = strain_ue.shape[0]
        t = (first_sample + np.arange(n)) / self._rate
        noise, lost = self._random_part(first_sample, n)
        shift_pm = strain_ue * self.k_pm_per_ue + self.drift_pm(t) + noise
        out = quantise_nm(self.reference_nm + shift_pm * 1e-3)
        out[:, self._stuck] = quantise_nm(self.reference_nm[self._stuck])
        out[lost] = np.nan
        out[:, self._dead] = np.nan
        return out
