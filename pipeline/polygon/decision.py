"""The decision rule: a wheel's per-order roughness level against the healthy wheels.

Per channel and order, the reference is the robust location and spread of ``log10 PI`` over
the train's wheels on that rail, blended with the site's baseline for the speed bin (weights
= wheel counts, the site's capped).

The verdict comes from the wheel-force channel (``pipeline/polygon/force.py``): its PI
excess over the reference, ``sqrt(PI^2 - PI_ref^2)``, divided by the calibrated gain, is a
roughness level in dB re 1 um per order.  An order is flagged when that level reaches
``min_level_db`` and PI is at least ``ratio_threshold`` times the reference; the dominant
order is the flagged order standing out most from its reference.  A threshold in dB is a statement about the
wheel (healthy treads carry a few dB of roughness at every order), not about the train.

The layout channels (rosette, vertical, rail base) are flagged the thesis way (z and ratio
against the reference) for the evidence shown with the verdict.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.polygon.channels import Channel
from pipeline.polygon.robust import robust_columns


@dataclass(frozen=True)
class ChannelEvidence:
    """One channel of one wheel; arrays have shape (n_orders,), index 0 = order 1.

    ``log_pi`` is NaN where the order could not be measured, ``mu``/``sigma`` are NaN where
    no reference exists; ``flags`` marks orders exceeding the reference.
    """

    channel: Channel
    log_pi: np.ndarray
    mu: np.ndarray
    sigma: np.ndarray
    flags: np.ndarray

    @property
    def judgeable(self) -> np.ndarray:
        return np.isfinite(self.log_pi) & np.isfinite(self.mu)


def train_statistics(log_pi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Median, spread (1.4826 MAD) and count of each order over a train's wheels.

    Parameters
    ----------
    log_pi : ndarray, shape (n_wheels, n_orders)
        log10 PI, NaN where not measured.
    """
    return robust_columns(log_pi)


def reference(train: tuple[np.ndarray, np.ndarray, np.ndarray],
              site: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
              min_wheels: int, memory_wheels: int, min_spread: float) -> tuple[np.ndarray, np.ndarray]:
    """Blend train and site statistics into a per-order reference (mu, sigma), log10 PI.

    Either source counts only with at least ``min_wheels`` wheels behind it; orders with
    neither are NaN (not judgeable).
    """
    t_med, t_spread, t_count = train
    t_weight = np.where((t_count >= min_wheels) & np.isfinite(t_med), t_count, 0.0)
    if site is None:
        s_med = s_spread = np.full_like(t_med, np.nan)
        s_weight = np.zeros_like(t_med)
    else:
        s_med, s_spread, s_weight = site
        s_weight = np.where((s_weight >= min_wheels) & np.isfinite(s_med) & np.isfinite(s_spread),
                            np.minimum(s_weight, memory_wheels), 0.0)
    total = t_weight + s_weight
    share = np.divide(t_weight, total, out=np.zeros_like(total), where=total > 0)
    mu = np.where(total > 0, share * np.nan_to_num(t_med) + (1 - share) * np.nan_to_num(s_med), np.nan)
    var = share * np.nan_to_num(t_spread) ** 2 + (1 - share) * np.nan_to_num(s_spread) ** 2
    sigma = np.where(total > 0, np.maximum(np.sqrt(var), min_spread), np.nan)
    return mu, sigma


def flag_orders(log_pi: np.ndarray, mu: np.ndarray, sigma: np.ndarray, z_threshold: float,
                ratio_threshold: float) -> np.ndarray:
    """Orders whose PI stands out from the reference by both criteria, shape (n_orders,)."""
    with np.errstate(invalid="ignore"):
        rise = log_pi - mu
        return (rise >= z_threshold * sigma) & (rise >= np.log10(ratio_threshold))


@dataclass(frozen=True)
class ForceEvidence:
    """The wheel-force channel of one wheel; arrays of shape (n_orders,), index 0 = order 1.

    ``level_db``: roughness level (dB re 1 um RMS) of the PI excess, NaN where the order is
    not judgeable, not calibrated, or shows no excess.
    """

    key: str
    log_pi: np.ndarray
    mu: np.ndarray
    sigma: np.ndarray
    level_db: np.ndarray
    flags: np.ndarray

    @property
    def judgeable(self) -> np.ndarray:
        return np.isfinite(self.log_pi) & np.isfinite(self.mu)

    def excess_squared(self) -> np.ndarray:
        """PI^2 - PI_ref^2 where positive, else 0; NaN where not judgeable."""
        out = np.maximum(10.0 ** (2 * self.log_pi) - 10.0 ** (2 * self.mu), 0.0)
        return np.where(self.judgeable, out, np.nan)


def excess_level_db(log_pi: np.ndarray, mu: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """Roughness level, dB re 1 um RMS, of the PI excess over the reference.

    ``gain``: PI per um RMS roughness per order (NaN = not calibrated).  NaN where there is
    no excess or no gain.
    """
    with np.errstate(invalid="ignore", divide="ignore"):
        excess = np.sqrt(np.maximum(10.0 ** (2 * log_pi) - 10.0 ** (2 * mu), 0.0))
        level = 20 * np.log10(excess / gain)
    return np.where(np.isfinite(level), level, np.nan)


def flag_levels(log_pi: np.ndarray, mu: np.ndarray, level_db: np.ndarray, orders: np.ndarray,
                min_order: int, min_level_db: float, ratio_threshold: float) -> np.ndarray:
    """Orders (>= ``min_order``) whose level and PI ratio both reach their thresholds."""
    with np.errstate(invalid="ignore"):
        return ((orders >= min_order) & (level_db >= min_level_db)
                & (log_pi - mu >= np.log10(ratio_threshold)))


@dataclass(frozen=True)
class WheelDecision:
    detected: bool
    order: int | None
    level_db: float | None
    uncovered_orders: list[int]
    energy: float = 0.0  # PI excess energy at the dominant order (PI^2 - ref^2)


def decide(force: ForceEvidence | None, min_order_judged: int, n_orders: int) -> WheelDecision:
    """Wheel-level verdict from the wheel-force channel's flags."""
    orders = np.arange(1, n_orders + 1)
    wanted = orders >= min_order_judged
    if force is None:
        return WheelDecision(False, None, None, [int(h) for h in orders[wanted]])
    uncovered = [int(h) for h in orders[wanted & ~force.judgeable]]
    if not force.flags.any():
        return WheelDecision(False, None, None, uncovered)
    # The order standing out most from its healthy floor: low orders at low speed have a high
    # floor (little force per um), where a modest ratio already reads as many dB.
    best = int(np.argmax(np.where(force.flags, force.log_pi - force.mu, -np.inf)))
    return WheelDecision(True, best + 1, float(force.level_db[best]), uncovered,
                         float(force.excess_squared()[best]))
