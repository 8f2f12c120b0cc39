"""Train motion: distance travelled from a constant speed or a piecewise-linear profile."""

from __future__ import annotations

import numpy as np


class Motion:
    """Distance travelled by a train since its entry time.

    Parameters
    ----------
    profile : sequence of (t_rel_s, kmh)
        Speed breakpoints, linear in between, constant after the last one.  A constant
        speed is the single point ``[(0, kmh)]``.
    """

    def __init__(self, profile: list[tuple[float, float]]):
        pts = np.asarray(profile, dtype=float).reshape(-1, 2)
        self._t = pts[:, 0]
        self._v = pts[:, 1] / 3.6
        seg_dist = np.diff(self._t) * (self._v[:-1] + self._v[1:]) / 2
        self._s = np.concatenate([[0.0], np.cumsum(seg_dist)])

    def speed_mps(self, t_rel_s: np.ndarray) -> np.ndarray:
        """Speed at times after entry, m/s, same shape as ``t_rel_s``."""
        return np.interp(t_rel_s, self._t, self._v)

    def distance_m(self, t_rel_s: np.ndarray) -> np.ndarray:
        """Distance travelled at times after entry, m (0 before entry)."""
        t = np.clip(np.asarray(t_rel_s, dtype=float), 0, None)
        k = np.clip(np.searchsorted(self._t, t, side="right") - 1, 0, len(self._t) - 1)
        dt = t - self._t[k]
        v0 = self._v[k]
        accel = np.zeros_like(v0)
        inner = k < len(self._t) - 1
        accel[inner] = (self._v[k[inner] + 1] - v0[inner]) / (self._t[k[inner] + 1] - self._t[k[inner]])
        return self._s[k] + v0 * dt + 0.5 * accel * dt**2

    def time_at_distance(self, s_m: np.ndarray) -> np.ndarray:
        """First time after entry at which the train has travelled ``s_m`` metres, s."""
        s = np.asarray(s_m, dtype=float)
        k = np.clip(np.searchsorted(self._s, s, side="left") - 1, 0, len(self._t) - 1)
        ds = s - self._s[k]
        v0 = self._v[k]
        inner = k < len(self._t) - 1
        accel = np.zeros_like(v0)
        accel[inner] = (self._v[k[inner] + 1] - v0[inner]) / (self._t[k[inner] + 1] - self._t[k[inner]])
        # Solve s = v0 t + a t^2 / 2 for the smallest t >= 0 (stable form of the root).
        disc = np.sqrt(np.clip(v0**2 + 2 * accel * ds, 0, None))
        with np.errstate(divide="ignore", invalid="ignore"):
            dt = np.where(v0 + disc > 0, 2 * ds / (v0 + disc), 0.0)
        return self._t[k] + dt
