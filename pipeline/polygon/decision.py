"""The decision rule: a wheel against the healthy wheels of its train and of its site.

Per channel and order, the reference is the robust location and spread of ``log10 PI`` over
the train's wheels on that rail, blended with the site's baseline for the speed bin (weights
= wheel counts, the site's capped).  A (channel, order) is flagged when it exceeds the
reference by ``z_threshold`` spreads and by a factor ``ratio_threshold``.  A wheel is
polygonal at order ``h`` when, in one layout, at least ``min_agreeing[layout]`` channels
flag an order within ``h +- order_tolerance``; the dominant order maximises the flagged
excess energy in that neighbourhood.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from pipeline.polygon.channels import Channel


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

    def excess_squared(self) -> np.ndarray:
        """PI^2 - PI_ref^2 where positive, else 0; NaN where not judgeable."""
        pi, ref = 10.0 ** self.log_pi, 10.0 ** self.mu
        out = np.maximum(pi ** 2 - ref ** 2, 0.0)
        return np.where(self.judgeable, out, np.nan)


def train_statistics(log_pi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Median, spread (1.4826 MAD) and count of each order over a train's wheels.

    Parameters
    ----------
    log_pi : ndarray, shape (n_wheels, n_orders)
        log10 PI, NaN where not measured.
    """
    count = np.isfinite(log_pi).sum(axis=0).astype(float)
    with warnings.catch_warnings():  # all-NaN orders are expected (too high for the rate)
        warnings.simplefilter("ignore", RuntimeWarning)
        median = np.nanmedian(log_pi, axis=0)
        spread = 1.4826 * np.nanmedian(np.abs(log_pi - median), axis=0)
    return median, spread, count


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
class WheelDecision:
    detected: bool
    order: int | None
    agreeing: dict[str, list[str]]
    uncovered_orders: list[int]
    energy: float = 0.0  # flagged PI excess energy around the dominant order (sum of PI^2 - ref^2)


def decide(evidence: list[ChannelEvidence], min_agreeing: dict[str, int], order_tolerance: int,
           min_order_judged: int, n_orders: int) -> WheelDecision:
    """Wheel-level verdict from its channels' flags."""
    orders = np.arange(1, n_orders + 1)
    kernel = np.ones(2 * order_tolerance + 1)
    support: dict[str, np.ndarray] = {}
    coverage = np.zeros(n_orders, bool)
    for layout, needed in min_agreeing.items():
        members = [e for e in evidence if e.channel.layout == layout]
        if not members:
            continue
        near = np.array([np.convolve(e.flags, kernel, mode="same") > 0 for e in members])
        support[layout] = near.sum(axis=0)
        coverage |= np.array([e.judgeable for e in members]).sum(axis=0) >= needed
        support[layout] = np.where(support[layout] >= needed, support[layout], 0)
    candidate = np.zeros(n_orders, bool)
    for s in support.values():
        candidate |= s > 0
    candidate &= orders >= min_order_judged
    uncovered = [int(h) for h in orders[(orders >= min_order_judged) & ~coverage]]
    if not candidate.any():
        return WheelDecision(False, None, {}, uncovered)
    energy = np.zeros(n_orders)
    for e in evidence:
        if e.channel.layout in support and (support[e.channel.layout] > 0).any():
            energy += np.where(e.flags, np.nan_to_num(e.excess_squared()), 0.0)
    score = np.convolve(energy, kernel, mode="same")
    score[~candidate] = -np.inf
    peak = int(np.argmax(score))
    # The rail base splits order h into h-1 and h+1: the energy centroid around the best
    # neighbourhood recovers h where the argmax alone would pick a sideband.
    around = slice(max(peak - order_tolerance - 1, 0), peak + order_tolerance + 2)
    centroid = np.sum(orders[around] * energy[around]) / np.sum(energy[around])
    best = int(np.clip(np.rint(centroid), 1, n_orders)) - 1
    if not candidate[best]:
        best = peak
    window = slice(max(best - order_tolerance, 0), best + order_tolerance + 1)
    agreeing = {layout: [e.channel.name for e in evidence
                         if e.channel.layout == layout and e.flags[window].any()]
                for layout, s in support.items() if s[best] > 0}
    return WheelDecision(True, best + 1, agreeing, uncovered, float(score[peak]))
