"""Roughness level (dB re 1 um) from the PI excess of a polygonal wheel.

The simulator (``bench/polygon_calibrate.py``) rolls wheels of known order and level past the
array at a grid of speeds; for the wheel-force channel (class ``wheel_force``), every order
and speed the table holds ``log10`` of the PI excess ``sqrt(PI^2 - PI_ref^2)`` per
micrometre RMS roughness.  The response is linear in the roughness amplitude (thesis section
4.2.3), so ``level_db = 20 log10(excess / gain)``.  The gain rises with speed through the
wheel/track receptance: order h excites v h / (pi D) Hz, and the gain is a function of that
frequency, so the table's rows (speeds) are pooled into one curve of frequency, interpolated
linearly in ``log f``.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator


class LevelCalibration(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    version: str = Field(description="where the table came from (generator, scenario, date)")
    speeds_kmh: list[float] = Field(min_length=1, description="calibrated speeds, increasing, km/h")
    orders: list[int] = Field(min_length=1, description="calibrated orders, increasing")
    diameter_m: float = Field(0.92, gt=0.3, lt=1.6, description="rolling diameter of the calibration wheels, m")
    log10_gain: dict[str, list[list[float | None]]] = Field(
        description="per channel class ('wheel_force'), [speed][order] log10 of the PI excess per um RMS "
        "roughness; None = not measured")

    @model_validator(mode="after")
    def _shapes(self) -> LevelCalibration:
        if any(b <= a for a, b in zip(self.speeds_kmh, self.speeds_kmh[1:])):
            raise ValueError("speeds_kmh must be strictly increasing")
        if any(b <= a for a, b in zip(self.orders, self.orders[1:])):
            raise ValueError("orders must be strictly increasing")
        for name, table in self.log10_gain.items():
            if len(table) != len(self.speeds_kmh) or any(len(row) != len(self.orders) for row in table):
                raise ValueError(f"log10_gain.{name}: must be {len(self.speeds_kmh)} speeds x "
                                 f"{len(self.orders)} orders")
        return self

    def gains(self, channel_class: str, speeds_kmh: np.ndarray, n_orders: int,
              diameters_m: np.ndarray | float | None = None) -> np.ndarray:
        """PI excess per um RMS roughness for orders 1..n_orders of wheels at given speeds.

        The force a polygon drives depends on its frequency ``f = h v / (pi D)`` (the
        wheel/track receptance), not on order and speed apart; every table entry is a point
        of that curve, so all speeds' entries are pooled and ``log10 gain`` is interpolated
        linearly in ``log f``.

        Parameters
        ----------
        channel_class : str
        speeds_kmh : ndarray, shape (n_wheels,)
        n_orders : int
        diameters_m : float or ndarray of shape (n_wheels,), optional
            The wheels' rolling diameters (default: the calibration's).

        Returns
        -------
        ndarray, shape (n_wheels, n_orders)
            NaN where not calibrated (unknown class, frequency outside the calibrated range).
        """
        speeds = np.atleast_1d(np.asarray(speeds_kmh, dtype=float))
        diameters = np.broadcast_to(np.asarray(self.diameter_m if diameters_m is None else diameters_m,
                                               dtype=float), speeds.shape)
        out = np.full((speeds.size, n_orders), np.nan)
        table = self.log10_gain.get(channel_class)
        if table is None:
            return out
        values = np.array([[np.nan if v is None else v for v in row] for row in table])  # (speed, order)
        frequency = np.outer(self.speeds_kmh, self.orders) / (3.6 * np.pi * self.diameter_m)
        known = np.isfinite(values)
        f_known, order = np.unique(frequency[known], return_inverse=True)
        log_gain = np.bincount(order, values[known]) / np.bincount(order)  # equal frequencies averaged
        wanted = np.outer(speeds, np.arange(1, n_orders + 1)) / (3.6 * np.pi * diameters[:, None])
        inside = (wanted >= f_known[0]) & (wanted <= f_known[-1])
        here = np.log(np.clip(wanted, f_known[0], f_known[-1]))
        out[inside] = 10 ** np.interp(here[inside], np.log(f_known), log_gain)
        return out

def builtin_calibration() -> LevelCalibration:
    """The table derived from the project's simulator (``pipeline/polygon/calibration_data.py``)."""
    from pipeline.polygon.calibration_data import CALIBRATION

    return LevelCalibration.model_validate(CALIBRATION)
