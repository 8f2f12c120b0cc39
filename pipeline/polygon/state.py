"""What the polygon detector remembers of a site: healthy-wheel PI per channel, speed and order.

For every channel key (``layout/channel``) and speed bin, per order, the robust location
(median) and spread (1.4826 MAD) of ``log10 PI`` of the wheels that were judged healthy, and
the weight (in wheels) behind them.  A train merges into the state with weight equal to its
wheel count, the state's weight capped so that old trains fade out.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from pipeline.polygon.robust import robust_columns

POLYGON_STATE_SCHEMA = "trackside.polygon_state/1"


class OrderBaseline(BaseModel):
    """Per order (index 0 = order 1): log10 PI median, spread, and weight in wheels."""

    model_config = ConfigDict(extra="forbid")

    median: list[float | None]
    spread: list[float | None]
    weight: list[float]

    def arrays(self, n_orders: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(median, spread, weight), each shape (n_orders,), NaN / 0 where unknown."""
        def pad(values: list, fill: float) -> np.ndarray:
            out = np.full(n_orders, fill)
            head = np.array([fill if v is None else v for v in values[:n_orders]], dtype=float)
            out[:head.size] = head
            return out
        return pad(self.median, np.nan), pad(self.spread, np.nan), pad(self.weight, 0.0)

    @classmethod
    def from_arrays(cls, median: np.ndarray, spread: np.ndarray, weight: np.ndarray) -> OrderBaseline:
        def listed(a: np.ndarray) -> list[float | None]:
            return [None if not np.isfinite(v) else float(v) for v in a]
        return cls(median=listed(median), spread=listed(spread), weight=[float(v) for v in weight])


class PolygonSiteState(BaseModel):
    model_config = ConfigDict(extra="forbid", populate_by_name=True)

    schema_: str = Field(default=POLYGON_STATE_SCHEMA, alias="schema")
    trains: int = Field(0, ge=0, description="passages merged so far")
    baselines: dict[str, dict[str, OrderBaseline]] = Field(
        default_factory=dict, description="channel key -> speed bin -> per-order baseline")

    def to_json(self) -> dict:
        return self.model_dump(by_alias=True, mode="json")

    @classmethod
    def from_json(cls, data: dict) -> PolygonSiteState:
        if data.get("schema") != POLYGON_STATE_SCHEMA:
            raise ValueError(f"polygon site state: schema must be {POLYGON_STATE_SCHEMA!r}, "
                             f"got {data.get('schema')!r}")
        return cls.model_validate(data)

    def lookup(self, channel_key: str, speed_bin: str, n_orders: int
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        baseline = self.baselines.get(channel_key, {}).get(speed_bin)
        return None if baseline is None else baseline.arrays(n_orders)

    def merged(self, observations: dict[tuple[str, str], np.ndarray], memory_wheels: int) -> PolygonSiteState:
        """A new state with one train's healthy-wheel log10 PI merged in.

        Parameters
        ----------
        observations : dict
            (channel key, speed bin) -> log10 PI of the healthy wheels, shape
            (n_wheels, n_orders), NaN where not judged.
        memory_wheels : int
            Cap of the weight the existing baseline keeps.
        """
        baselines = {k: dict(v) for k, v in self.baselines.items()}
        for (key, speed_bin), values in sorted(observations.items()):
            n_orders = values.shape[1]
            median, spread, counts = robust_columns(values)
            old = self.lookup(key, speed_bin, n_orders)
            if old is not None:
                old_median, old_spread, old_weight = old
                old_weight = np.where(np.isfinite(old_median), np.minimum(old_weight, memory_wheels), 0.0)
                total = old_weight + counts
                share = np.divide(counts, total, out=np.zeros_like(total), where=total > 0)
                median = _blend(old_median, median, share)
                spread = _blend(old_spread, spread, share)
                counts = total
            baselines.setdefault(key, {})[speed_bin] = OrderBaseline.from_arrays(median, spread, counts)
        return PolygonSiteState(trains=self.trains + 1, baselines=baselines)


def _blend(old: np.ndarray, new: np.ndarray, share_new: np.ndarray) -> np.ndarray:
    out = np.where(np.isfinite(old), old, new)
    both = np.isfinite(old) & np.isfinite(new)
    out[both] = (1 - share_new[both]) * old[both] + share_new[both] * new[both]
    return out


def speed_bin(speed_kmh: float, ratio: float) -> str:
    """Label of the speed bin holding ``speed_kmh``: bin k spans [ratio^k, ratio^(k+1)) km/h."""
    return str(math.floor(math.log(speed_kmh) / math.log(ratio)))

