"""Axles from the wheel pulses of all foot gratings of both rails.

Every axle draws a straight line ``x = x_mid + v (t - t_mid)`` through the (x, t) points
of its pulses on both rails.  Projecting each pulse onto the array middle with the
train's speed, ``tau = t - (x - x_mid) / v``, puts the pulses of one axle together and
those of the next axle at least one wheelbase (>= 1.83 m) away, so a 1-D split in
``tau`` separates axles; the split is redone with the axle's own fitted speed so a
braking train is not cut into pieces.  An axle is complete once its own line says it
is ``finalize_m`` past the far end of the array.  Only the earliest pulse of each
grating in a group is taken for the axle, so two axles lumped together by a wrong speed
come apart again.

A light wheel with a flat loses contact after the impact: its strain dips below the
pulse trigger's off level and rises again, so some gratings see its pulse in two.  A
pulse that starts within ``dip_m`` of travel after the latest axle's own pulse on that
grating ended, and lies within ``split_m`` of that axle's line, is taken as that axle's
split pulse and never groups into an axle of its own (dips measured 0.01-0.05 m; the
next axle's pulse starts about a metre or more later).
"""

from __future__ import annotations

import functools
import math
import operator
import statistics
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class AxlePass:
    """One axle crossing the array.

    Attributes
    ----------
    t_mid_s : float
        Time the axle passes the middle of the foot array, s.
    velocity_mps : float
        Signed speed along the layout axis (positive = ``+x``), m/s.
    n_gratings : int
        Foot gratings whose pulse entered the fit.
    rails : tuple of str
        Rails on which the axle was seen.
    """

    t_mid_s: float
    velocity_mps: float
    n_gratings: int
    rails: tuple[str, ...]


def fit_line(x_m: np.ndarray, t_s: np.ndarray, x_mid_m: float) -> tuple[float, float, np.ndarray]:
    """Least-squares ``x = x_mid + v (t - t_mid)`` with outlier rejection.

    Parameters
    ----------
    x_m, t_s : np.ndarray
        Grating positions and pulse times, shape (n,), at least two distinct times.
    x_mid_m : float

    Returns
    -------
    t_mid_s, velocity_mps : float
    inliers : np.ndarray
        bool, shape (n,); points within 5 robust sigmas (at least 3 cm) of the line.
    """
    # an axle has a few dozen points: plain floats, where numpy's per-call cost would
    # be most of the time
    x_all, t_all = x_m.tolist(), t_s.tolist()
    inliers = None  # indices of the points in the fit; None: every point
    t_in, x_in = t_all, x_all
    for _ in range(3):
        t_bar, x_bar = sum(t_in) / len(t_in), sum(x_in) / len(x_in)
        dt = [t - t_bar for t in t_in]
        sxx = sum(map(operator.mul, dt, dt))
        v = sum(map(operator.mul, dt, [x - x_bar for x in x_in])) / sxx if sxx > 0 else 0.0
        residual = [abs(x - (x_bar + v * (t - t_bar))) for x, t in zip(x_all, t_all)]
        if max(residual) <= 0.03:
            break  # every point on the line: nothing to reject
        r_in = residual if inliers is None else [residual[i] for i in inliers]
        centre = statistics.median(r_in)
        limit = max(5 * 1.4826 * statistics.median([abs(r - centre) for r in r_in]), 0.03)
        keep = [i for i, r in enumerate(residual) if r <= limit]
        if len(keep) < 2 or (len(keep) == len(x_all) if inliers is None else keep == inliers):
            break
        inliers = keep
        t_in, x_in = [t_all[i] for i in keep], [x_all[i] for i in keep]
    t_mid = t_bar + (x_mid_m - x_bar) / v if v != 0 else t_bar
    t_mid, v = _with_curvature(x_in, t_in, x_mid_m, t_mid, v)
    mask = np.ones(len(x_all), dtype=bool)
    if inliers is not None:
        mask[:] = False
        mask[inliers] = True
    return t_mid, v, mask


def _with_curvature(x_m: list[float], t_s: list[float], x_mid_m: float, t_mid: float,
                    v: float) -> tuple[float, float]:
    """Refine the middle time and speed with a quadratic ``x(t)`` (points as lists).

    A train that speeds up or brakes hard changes speed while it crosses the 3 m; the
    quadratic gives the speed when the axle is at the middle instead of the mean speed.
    The line's answer is kept when the quadratic is ill-posed or disagrees wildly.
    """
    if len(x_m) < 6 or v == 0:
        return t_mid, v
    tau = [t - t_mid for t in t_s]
    tau_min, tau_max = min(tau), max(tau)
    scale = max(abs(tau_min), abs(tau_max), 1e-9)  # normal equations in a well-scaled variable
    u = [t / scale for t in tau]
    u2 = [a * a for a in u]
    y = [x - x_mid_m for x in x_m]
    mul = operator.mul
    n, s1, s2 = float(len(u)), sum(u), sum(u2)
    s3, s4 = sum(map(mul, u, u2)), sum(map(mul, u2, u2))
    b0, b1, b2 = sum(y), sum(map(mul, u, y)), sum(map(mul, u2, y))
    # Cramer's rule on the 3x3 normal equations [[n, s1, s2], [s1, s2, s3], [s2, s3, s4]]
    det = n * (s2 * s4 - s3 * s3) - s1 * (s1 * s4 - s3 * s2) + s2 * (s1 * s3 - s2 * s2)
    if abs(det) < 1e-12 * max(1.0, n * s2 * s4):
        return t_mid, v
    c0 = (b0 * (s2 * s4 - s3 * s3) - s1 * (b1 * s4 - s3 * b2) + s2 * (b1 * s3 - s2 * b2)) / det
    c1 = (n * (b1 * s4 - s3 * b2) - b0 * (s1 * s4 - s3 * s2) + s2 * (s1 * b2 - b1 * s2)) / det
    c2 = (n * (s2 * b2 - b1 * s3) - s1 * (s1 * b2 - b1 * s2) + b0 * (s1 * s3 - s2 * s2)) / det
    c1, c2 = c1 / scale, c2 / (scale * scale)
    if c2 == 0:
        return t_mid, v
    disc = c1 * c1 - 4 * c2 * c0
    if disc < 0:
        return t_mid, v
    root_a, root_b = (-c1 + math.sqrt(disc)) / (2 * c2), (-c1 - math.sqrt(disc)) / (2 * c2)
    root = root_a if abs(root_a) <= abs(root_b) else root_b
    v_mid = c1 + 2 * c2 * root
    if not v_mid * v > 0 or abs(v_mid - v) > 0.5 * abs(v) or abs(root) > tau_max - tau_min:
        return t_mid, v
    return t_mid + root, v_mid


def leading_velocity(x_m: np.ndarray, t_s: np.ndarray, column: np.ndarray) -> float | None:
    """Speed of the leading axle from the first pulse of every grating (Theil-Sen), m/s.

    The first pulse a grating sees belongs to the leading axle, whatever the direction;
    the robust slope ignores the odd grating that missed it.  None with < 4 positions.
    """
    first_of: dict[int, int] = {}
    for k, c in enumerate(column.tolist()):
        first_of.setdefault(c, k)
    first = np.fromiter(first_of.values(), dtype=np.int64, count=len(first_of))
    x, t = x_m[first], t_s[first]
    if len(set(x.tolist())) < 4:
        return None
    # Theil-Sen: the median slope over all pairs of distinct times (each pair once, either way round)
    i, j = _pairs(first.size)
    dt = t[j] - t[i]
    distinct = dt != 0
    if not distinct.any():
        return None
    slopes = np.sort((x[j] - x[i])[distinct] / dt[distinct])
    half = slopes.size // 2
    slope = float(slopes[half] if slopes.size % 2 else (slopes[half - 1] + slopes[half]) / 2)  # np.median's
    return slope if np.isfinite(slope) and slope != 0 else None


@functools.lru_cache(maxsize=64)
def _pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices (i, j) of every pair i < j of n items (``np.triu_indices(n, 1)``), cached
    (read-only)."""
    i, j = np.triu_indices(n, 1)
    i.flags.writeable = j.flags.writeable = False
    return i, j


class AxleTracker:
    """Collects pulses of one passage and turns them into axles, in order.

    Parameters
    ----------
    x_min_m, x_max_m : float
        Extent of the foot array.
    min_gratings : int
        Distinct gratings an axle needs.
    split_m : float
        Gap (in metres at the train's speed) between two axles' projected pulses.
    dip_m : float
        Longest dip (metres of travel) between an axle's pulse on a grating and a split
        pulse of the same wheel there.
    finalize_m : float
        Distance past the far end after which an axle is complete.
    min_speed_mps : float
        Smallest speed used for projections and time-outs.
    max_speed_mps, slack_m : float
        Top speed of any train, and how far a wheel may be past a grating when its pulse
        there is placed (for :meth:`earliest_middle_s`).
    column_rails : np.ndarray
        str, shape (m,): the rail of every column a pulse can come from.
    """

    def __init__(self, x_min_m: float, x_max_m: float, min_gratings: int, split_m: float, dip_m: float,
                 finalize_m: float, min_speed_mps: float, max_speed_mps: float, slack_m: float,
                 column_rails: np.ndarray):
        self.column_rails = np.asarray(column_rails)
        self.x_mid = 0.5 * (x_min_m + x_max_m)
        self.half_span = 0.5 * (x_max_m - x_min_m)
        self.min_gratings = min_gratings
        self.split_m = split_m
        self.dip_m = dip_m
        self.finalize_m = finalize_m
        self.min_speed = min_speed_mps
        self.max_speed = max_speed_mps
        self.slack_m = slack_m
        self.direction: int | None = None  # +1/-1 once the first axle is complete
        self.velocity_hint: float | None = None
        self.dropped_clusters = 0
        self.axles_done = 0
        # axle number (1 = first completed) -> (split pulses taken as its own, farthest m)
        self.split_pulses: dict[int, tuple[int, float]] = {}
        # the latest axle: t_mid_s, velocity, when its pulse ended on each column (NaN: none)
        # and the longest dip before a split pulse, s
        self._last_axle: tuple[float, float, np.ndarray, float] | None = None
        self._x = np.empty(0)
        self._t = np.empty(0)
        self._col = np.empty(0, dtype=np.int64)
        self._span = np.empty((0, 2))  # start and end time of each pulse, s
        # the pulses of the latest run of blocks (see offer), the first _released of them
        # found so far and the first _merged of those in the pool
        self._offered = (np.empty(0), np.empty(0), np.empty(0, dtype=np.int64), np.empty((0, 2)))
        self._released = self._merged = 0
        self._offered_bound: tuple[int | None, list[float]] | None = None  # (direction, per pulse)
        self._offered_split: tuple[int, set[int]] | None = None  # (axles done, split pulses of the latest)
        # pulses dropped as too few for an axle since the last axle: they may be the next
        # axle's first ones (a train standing on the array), so they still bound it
        self._dropped_x = np.empty(0)
        self._dropped_t = np.empty(0)
        self._bound: float | None = np.inf  # earliest_middle_s; None: to be recomputed

    def offer(self, x_m: np.ndarray, t_s: np.ndarray, column: np.ndarray, span_s: np.ndarray) -> None:
        """The pulses of a run of blocks, in the order they were found: grating position,
        time and column (shape (p,)), start and end time (shape (p, 2)), s.

        :meth:`release` lets them in, a growing prefix at a time; those never released by
        the next ``offer`` are forgotten (the run was looked at again).
        """
        self._merge_released()
        self._offered = (x_m, t_s, column, span_s)
        self._released = self._merged = 0
        self._offered_bound = self._offered_split = None

    def release(self, n: int) -> None:
        """The first ``n`` offered pulses are found; they join the pool at the next update."""
        if self._bound is not None and n > self._released:
            if self._offered_bound is None or self._offered_bound[0] != self.direction:
                x, t, _, _ = self._offered
                self._offered_bound = (self.direction, self._middle_bounds(x, t).tolist())
            fresh = self._offered_bound[1][self._released:n]
            if self._last_axle is not None:  # split pulses of the latest axle bound nothing
                split = self._offered_split_of_last()
                if split:
                    fresh = [b for i, b in enumerate(fresh, start=self._released) if i not in split]
            self._bound = min(self._bound, min(fresh, default=np.inf))
        self._released = n

    def _merge_released(self) -> None:
        if self._released > self._merged:
            fresh = slice(self._merged, self._released)
            split = self._last_axle is not None and any(
                fresh.start <= i < fresh.stop for i in self._offered_split_of_last())
            self._x, self._t, self._col, self._span = (
                np.concatenate([pool, offered[fresh]]) for pool, offered
                in zip((self._x, self._t, self._col, self._span), self._offered))
            self._merged = self._released
            if split:
                self._absorb_split_pulses()

    def _offered_split_of_last(self) -> set[int]:
        """Offered pulses that are split pulses of the latest axle (the pool's were taken
        when it completed and as they were merged)."""
        if self._offered_split is None or self._offered_split[0] != self.axles_done:
            self._offered_split = (self.axles_done, set(self._split_of_last(*self._offered).tolist()))
        return self._offered_split[1]

    def _apart_m(self, x_m: np.ndarray, t_s: np.ndarray) -> np.ndarray:
        """Distance of pulses (shape (p,)) from the latest axle's line, in metres of travel."""
        t_mid, v, _, _ = self._last_axle
        return np.abs(t_s - (x_m - self.x_mid) / v - t_mid) * abs(v)

    def _split_of_last(self, x_m: np.ndarray, t_s: np.ndarray, column: np.ndarray,
                       span_s: np.ndarray) -> np.ndarray:
        """Indices of the pulses (arrays as in :meth:`offer`) that are split pulses of the
        latest axle."""
        _, _, own_end, dip_s = self._last_axle
        dip = span_s[:, 0] - own_end[column]  # NaN where the axle had no pulse
        split = np.flatnonzero((dip >= 0) & (dip < dip_s))
        return split[self._apart_m(x_m[split], t_s[split]) < self.split_m] if split.size else split

    def _absorb_split_pulses(self) -> None:
        """Take the pooled split pulses of the latest axle as its own (a pulse split in
        three parts: the third one's dip follows the second)."""
        if self._last_axle is None:
            return
        while self._t.size:
            split = self._split_of_last(self._x, self._t, self._col, self._span)
            if not split.size:
                return
            count, farthest = self.split_pulses.get(self.axles_done, (0, 0.0))
            apart = float(self._apart_m(self._x[split], self._t[split]).max())
            self.split_pulses[self.axles_done] = (count + split.size, max(farthest, apart))
            own_end = self._last_axle[2]
            own_end[self._col[split]] = np.fmax(own_end[self._col[split]], self._span[split, 1])
            self._offered_split = None  # a later dip may now follow the taken pulse
            self._drop(split)

    @property
    def pending(self) -> int:
        """Pulses not yet assigned to a completed axle."""
        return self._t.size + self._released - self._merged

    def earliest_middle_s(self) -> float:
        """Lower bound of the middle time of any axle still to come from the pooled pulses, s.

        A pulse at ``x`` at time ``t`` before the middle (in the travel direction; before
        the first axle every pulse counts as past it) belongs to an axle that is at the
        middle no sooner than ``(distance - slack_m) / max_speed_mps`` later; past the
        middle, no later than the distance at the slowest speed before.  Pulses dropped
        since the last completed axle count too.  inf when there are none.
        """
        if self._bound is None:
            self._merge_released()
            bound = np.minimum.reduce(self._middle_bounds(self._x, self._t), initial=np.inf)
            if self._dropped_t.size:
                bound = min(bound, np.minimum.reduce(self._middle_bounds(self._dropped_x, self._dropped_t)))
            self._bound = float(bound)
        return self._bound

    def _middle_bounds(self, x_m: np.ndarray, t_s: np.ndarray) -> np.ndarray:
        """The bound of :meth:`earliest_middle_s` from each pulse alone, s, shape (p,)."""
        if self.direction is not None:
            ahead = self.direction * (self.x_mid - x_m) - self.slack_m
        else:
            ahead = -np.abs(x_m - self.x_mid) - self.slack_m
        return t_s + ahead / np.where(ahead >= 0, self.max_speed, self.min_speed)

    def _clip(self, v: float) -> float:
        return math.copysign(max(abs(v), self.min_speed), v)

    def _first_cluster(self, velocity: float) -> tuple[np.ndarray, float, float]:
        """The pooled pulses of the first axle projected with ``velocity`` (indices), the
        widest gap between them and the gap to the next pulse (inf: none), s."""
        tau = self._t - (self._x - self.x_mid) / velocity
        order = np.argsort(tau, kind="stable")
        ordered = tau[order]
        gaps = ordered[1:] - ordered[:-1]
        apart = gaps > self.split_m / abs(velocity)
        first_break = int(apart.argmax()) if apart.size else 0
        if apart.size and apart[first_break]:
            return order[: first_break + 1], float(gaps[:first_break].max(initial=0.0)), float(gaps[first_break])
        return order, float(gaps.max(initial=0.0)), np.inf

    def _same_cluster(self, velocity: float, other: float, widest_s: float, after_s: float) -> bool:
        """Is the first cluster at speed ``other`` surely the one found at ``velocity``?

        Projecting with another speed moves every pulse's middle time by at most
        ``half_span * |1/velocity - 1/other|``: the cluster holds while its widest gap stays
        within the split and the gap after it beyond it (1 ns spared for rounding).
        """
        shift = self.half_span * abs(1 / velocity - 1 / other) + 1e-9
        split = self.split_m / abs(other)
        return widest_s + 2 * shift <= split < after_s - 2 * shift

    def update(self, t_now_s: float, final: bool = False) -> tuple[list[AxlePass], float | None]:
        """Complete every axle that has left the array by ``t_now_s`` (all when ``final``).

        Returns
        -------
        axles : list of AxlePass
            In passing order.
        next_check_s : float or None
            Nothing can complete before this time unless pulses are added (None: unknown).
        """
        self._merge_released()
        out: list[AxlePass] = []
        while self._t.size:
            hint = self.velocity_hint
            if hint is None:
                hint = leading_velocity(self._x, self._t, self._col)
                if hint is None:
                    if final:
                        self.dropped_clusters += 1
                        self._drop(np.arange(self._t.size))
                    return out, None
            cluster, widest, after = self._first_cluster(self._clip(hint))
            members = self._leading(cluster)
            fit = self._fit(members)
            if fit is not None and not self._same_cluster(self._clip(hint), self._clip(fit[1]), widest, after):
                own_cluster, _, _ = self._first_cluster(self._clip(fit[1]))
                # the earliest pulse per grating depends only on which pulses the cluster holds
                # (a grating's pulses never share a time)
                if own_cluster.size != cluster.size or (np.sort(own_cluster) != np.sort(cluster)).any():
                    own = self._leading(own_cluster)
                    if own.size != members.size or (own != members).any():  # its own speed splits differently
                        members = own
                        fit = self._fit(members)
            horizon = self._exit_time(members, fit, hint)
            if not final and t_now_s < horizon:
                return out, horizon
            if fit is None:
                self.dropped_clusters += 1
                self._dropped_x = np.concatenate([self._dropped_x, self._x[members]])
                self._dropped_t = np.concatenate([self._dropped_t, self._t[members]])
                self._drop(members)
                continue
            t_mid, v, inliers = fit
            used = members[inliers]
            out.append(AxlePass(t_mid, v, used.size,
                                tuple(sorted(set(self.column_rails[self._col[used]].tolist())))))
            self.velocity_hint = v
            if self.direction is None:
                self.direction = 1 if v > 0 else -1
            self._dropped_x, self._dropped_t = np.empty(0), np.empty(0)
            own_end = np.full(self.column_rails.size, np.nan)
            own_end[self._col[members]] = self._span[members, 1]
            self._drop(members)
            self.axles_done += 1
            self._last_axle = (t_mid, v, own_end, self.dip_m / abs(v))
            self._absorb_split_pulses()
        return out, None

    def _leading(self, members: np.ndarray) -> np.ndarray:
        """The earliest pulse of every grating among ``members``.

        Axles cross every grating in train order, so when a wrong speed has lumped two
        axles together (a train that speeds up hard), the first pulse per grating is the
        front one; the rest stay in the pool for the next axle.
        """
        # a few dozen pulses: plain Python beats a lexsort's per-call cost; ties keep the
        # first in ``members`` order, as a stable sort would
        earliest: dict[int, tuple[float, int]] = {}
        for i, c, t in zip(members.tolist(), self._col[members].tolist(), self._t[members].tolist()):
            if c not in earliest or t < earliest[c][0]:
                earliest[c] = (t, i)
        return np.array(sorted(i for _, i in earliest.values()), dtype=np.int64)

    def _fit(self, members: np.ndarray):
        """Line fit of pulses ``members``, one per grating (as :meth:`_leading` gives them,
        so their count is the gratings'); None with too few gratings in or after it."""
        if members.size < self.min_gratings:
            return None
        t_mid, v, inliers = fit_line(self._x[members], self._t[members], self.x_mid)
        if abs(v) < 1e-6 or np.count_nonzero(inliers) < self.min_gratings:
            return None
        return t_mid, v, inliers

    def _exit_time(self, members: np.ndarray, fit, hint: float) -> float:
        reach = self.half_span + self.finalize_m
        if fit is not None:
            return fit[0] + reach / abs(self._clip(fit[1]))
        # too few gratings (noise, or an axle only just arriving): wait until even the
        # slowest projection says it has passed
        tau = self._t[members] - (self._x[members] - self.x_mid) / self._clip(hint)
        return float(tau.max()) + reach / abs(self._clip(hint))

    def _drop(self, members: np.ndarray) -> None:
        self._bound = None
        keep = np.ones(self._t.size, dtype=bool)
        keep[members] = False
        self._x, self._t, self._col, self._span = self._x[keep], self._t[keep], self._col[keep], self._span[keep]
