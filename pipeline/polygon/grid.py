"""Every wheel of a rail on one axis: strain against the wheel's position on the rail.

A wheel window is sampled in time; the polygon detector works in space (a polygon is a
wavelength on the tread).  Each wheel's gratings are resampled, by linear interpolation in
time, at the instants its position line puts it over the points of one uniform position
grid ``x_m`` shared by all wheels of the rail.  Samples the window does not cover, and
gratings left out for that wheel, are NaN.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.polygon.alignment import WheelTrack


@dataclass(frozen=True)
class RailGrid:
    """Resampled strain of the wheels of one rail.

    ``x_m``: shape (n_x,), wheel position, m (layout axis).  ``strain_ue[group]``: shape
    (n_wheels, n_x, n_sensors_of_group), microstrain, NaN where unknown; ``sensor_ids[group]``
    names the last axis.
    """

    x_m: np.ndarray
    strain_ue: dict[str, np.ndarray]
    sensor_ids: dict[str, list[str]]

    @property
    def spacing_m(self) -> float:
        return float(self.x_m[1] - self.x_m[0])

    def columns(self, group: str) -> dict[str, np.ndarray]:
        """sensor id -> (n_wheels, n_x) strain of one group."""
        stack = self.strain_ue[group]
        return {sid: stack[:, :, j] for j, sid in enumerate(self.sensor_ids[group])}


def position_grid(x_lo_m: float, x_hi_m: float, spacing_m: float) -> np.ndarray:
    """Uniform grid covering ``[x_lo_m, x_hi_m]``, shape (n_x,)."""
    n = int(np.ceil((x_hi_m - x_lo_m) / spacing_m)) + 1
    return x_lo_m + spacing_m * np.arange(n)


def resample_group(x_m: np.ndarray, tracks: list[WheelTrack], t0_s: np.ndarray, rate_hz: float,
                   strains: list[np.ndarray | None]) -> np.ndarray:
    """Strain of one sampling group of every wheel at the wheel positions ``x_m``.

    Parameters
    ----------
    x_m : ndarray, shape (n_x,)
        Position grid, m.
    tracks : list of WheelTrack
        Each wheel's position line.
    t0_s : ndarray, shape (n_wheels,)
        Time of each window's first sample of the group, s.
    rate_hz : float
        The group's sample rate, Hz.
    strains : list of ndarray or None
        Per wheel, the group's strain, shape (frame_count, n_sensors), NaN columns for
        gratings not to use; None if the wheel's window lacks the group.

    Returns
    -------
    ndarray, shape (n_wheels, n_x, n_sensors)
    """
    n_sensors = next((s.shape[1] for s in strains if s is not None), 0)
    out = np.full((len(tracks), x_m.size, n_sensors), np.nan)
    for i, (track, data) in enumerate(zip(tracks, strains)):
        if data is None:
            continue
        position = (track.time_over(x_m) - t0_s[i]) * rate_hz  # fractional sample index
        inside = (position >= 0) & (position <= data.shape[0] - 1)
        k = np.minimum(np.floor(position[inside]).astype(int), data.shape[0] - 2)
        frac = (position[inside] - k)[:, None]
        out[i, inside] = data[k] * (1 - frac) + data[k + 1] * frac
    return out
