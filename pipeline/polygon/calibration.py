"""Roughness level (dB re 1 um) from the PI excess of a polygonal wheel.

The simulator (``bench/polygon_calibrate.py``) rolls wheels of known order and level past the
array at a grid of speeds; for the wheel-force channel (class ``wheel_force``), every order
and speed the table holds ``log10`` of the PI excess ``sqrt(PI^2 - PI_ref^2)`` per
micrometre RMS roughness.  The response is linear in the roughness amplitude (thesis section
4.2.3), so ``level_db = 20 log10(excess / gain)``.  The gain rises with speed through the
wheel/track receptance (order h excites v h / (pi D) Hz), hence one row per speed; between
grid speeds ``log10 gain`` is interpolated linearly in ``log speed``.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator


class LevelCalibration(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    version: str = Field(description="where the table came from (generator, scenario, date)")
    speeds_kmh: list[float] = Field(min_length=1, description="calibrated speeds, increasing, km/h")
    orders: list[int] = Field(min_length=1, description="calibrated orders, increasing")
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

    def gains(self, channel_class: str, speeds_kmh: np.ndarray, n_orders: int) -> np.ndarray:
        """PI excess per um RMS roughness for orders 1..n_orders at each speed.

        Returns
        -------
        ndarray, shape (n_speeds, n_orders)
            NaN where not calibrated (unknown class or order, speed outside the calibrated
            range).
        """
        speeds = np.atleast_1d(np.asarray(speeds_kmh, dtype=float))
        out = np.full((speeds.size, n_orders), np.nan)
        table = self.log10_gain.get(channel_class)
        if table is None:
            return out
        values = np.array([[np.nan if v is None else v for v in row] for row in table])  # (speed, order)
        log_speeds = np.log(self.speeds_kmh)
        inside = (speeds >= self.speeds_kmh[0]) & (speeds <= self.speeds_kmh[-1])
        here = np.log(np.where(inside, speeds, self.speeds_kmh[0]))
        for column, order in enumerate(self.orders):
            known = np.isfinite(values[:, column])
            if order <= n_orders and known.any():
                out[:, order - 1] = np.where(inside, 10 ** np.interp(here, log_speeds[known], values[known, column]),
                                             np.nan)
        return out

def builtin_calibration() -> LevelCalibration:
    """The table derived from the project's simulator (``pipeline/polygon/calibration_data.py``)."""
    from pipeline.polygon.calibration_data import CALIBRATION

    return LevelCalibration.model_validate(CALIBRATION)
