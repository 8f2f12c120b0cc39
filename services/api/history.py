"""Trend of one wheel's condition across passages."""

from __future__ import annotations

import numpy as np

from services.api.models import Trend

TREND_PASSAGES = 10        # the slope looks at this many latest passages
STABLE_SCORE_SLOPE = 0.2   # damage score per passage below which the wheel counts as stable
DAY_S = 86_400.0


def _slope(x: np.ndarray, y: np.ndarray) -> float | None:
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 2 or np.ptp(x[ok]) == 0:
        return None
    return float(np.polyfit(x[ok], y[ok], 1)[0])


def wheel_trend(points: list[dict]) -> Trend:
    """Least-squares slopes over the latest :data:`TREND_PASSAGES` passages (``points``
    oldest first, as :meth:`Store.wheel_history` returns them)."""
    recent = points[-TREND_PASSAGES:]
    if not recent:
        return Trend(passages=0, damage_score=None, damage_slope_per_passage=None,
                     flat_depth_slope_mm_per_day=None, polygon_level_slope_db_per_day=None, direction="unknown")
    t_days = np.array([p["t_s"] for p in recent]) / DAY_S
    score = np.array([p["damage_score"] for p in recent])
    depth = np.array([np.nan if p["flat_depth_mm"] is None else p["flat_depth_mm"] for p in recent])
    level = np.array([np.nan if p["polygon_level_db"] is None else p["polygon_level_db"] for p in recent])
    score_slope = _slope(np.arange(len(recent), dtype=float), score) if len(recent) >= 3 else None
    if score_slope is None:
        direction = "unknown"
    elif score_slope > STABLE_SCORE_SLOPE:
        direction = "worsening"
    elif score_slope < -STABLE_SCORE_SLOPE:
        direction = "improving"
    else:
        direction = "stable"
    return Trend(passages=len(points), damage_score=float(score[-1]), damage_slope_per_passage=score_slope,
                 flat_depth_slope_mm_per_day=_slope(t_days, depth),
                 polygon_level_slope_db_per_day=_slope(t_days, level), direction=direction)
