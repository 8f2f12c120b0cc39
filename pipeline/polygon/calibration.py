"""Roughness level (dB re 1 um) from the PI excess of a polygonal wheel.

The simulator (``bench/polygon_calibrate.py``) rolls wheels of known order and level past the
layout at a grid of speeds; for every channel class, order and speed the table holds
``log10`` of the *triplet excess* per micrometre RMS roughness, where the triplet excess of
order ``h`` is ``sqrt(sum over j = h-1..h+1 of max(PI_j^2 - PI_ref,j^2, 0))`` (the rail-base
strain spreads order ``h`` over its neighbours).  The response is linear in the roughness
amplitude (thesis section 4.2.3), so ``level_db = 20 log10(excess / gain)``.  The gain rises
with speed through the wheel/track receptance, hence one column per speed; between grid
speeds ``log10 gain`` is interpolated linearly in ``log speed``.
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
        description="per channel class ('rosette', 'vertical', 'rail_base@0.00', ...), "
        "[speed][order] log10 of the triplet PI excess per um RMS roughness; None = not measured")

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

    def gain(self, channel_class: str, order: int, speed_kmh: float) -> float | None:
        """Triplet PI excess per um RMS roughness, or None outside the calibrated range."""
        table = self.log10_gain.get(channel_class)
        if table is None or order not in self.orders:
            return None
        if not (self.speeds_kmh[0] <= speed_kmh <= self.speeds_kmh[-1]):
            return None
        column = self.orders.index(order)
        values = np.array([np.nan if row[column] is None else row[column] for row in table])
        known = np.isfinite(values)
        if not known.any():
            return None
        log_speeds = np.log(self.speeds_kmh)
        return float(10 ** np.interp(np.log(speed_kmh), log_speeds[known], values[known]))

    def level_db(self, channel_class: str, order: int, speed_kmh: float, excess: float) -> float | None:
        """Roughness level, dB re 1 um RMS, of a triplet PI excess; None if uncalibrated."""
        gain = self.gain(channel_class, order, speed_kmh)
        if gain is None or gain <= 0 or excess <= 0:
            return None
        return float(20 * np.log10(excess / gain))


def builtin_calibration() -> LevelCalibration:
    """The table derived from the project's simulator (``pipeline/polygon/calibration_data.py``)."""
    from pipeline.polygon.calibration_data import CALIBRATION

    return LevelCalibration.model_validate(CALIBRATION)
