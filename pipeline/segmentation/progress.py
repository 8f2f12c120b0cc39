"""What the segmenter knows for certain while a passage is open (``PassageProgress``).

At every progress step (a foot sample index on a fixed grid) the segmenter bounds the
middle time of every axle it has not completed yet; an axle is one of

* pooled pulses in the axle tracker (:meth:`AxleTracker.earliest_middle_s`);
* not yet seen at all: its pulse on the entry grating of either rail has not ended,
  so it is at most ``pulse_lag_m`` (+ one detection sample at top speed) past that
  grating and still has the rest of the way to the middle ahead of it.  Axles of one
  train share one speed: at most the last fitted axle's speed (plus a margin), growing
  by at most the largest acceleration, and never above the top speed;
* hidden by lost data: once a block loses most samples of both rails' entry gratings,
  an axle may have slipped past them unseen, so the bound stops at what such an axle
  could do from that block on, for the rest of the passage.

The completed axles whose windows are out are then the first ``axles_published``;
``t_known_s`` is the smallest of these bounds and the middle time of the first completed
axle whose windows are not out yet.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(slots=True)
class ProgressStep:
    """The foot-side facts of one progress step, fixed when the foot reached it.

    Attributes
    ----------
    passage_key : int
    index : int
        Foot sample index of the step: every foot sample before it has been looked at.
    t_s : float
        Time of ``index``, s.
    axles : int
        Axles completed by then.
    bound_rel_s : float
        No axle still to be completed passes the middle before this, s since the trigger.
    check_health : bool
        Grating health is judged again at this step.
    """

    passage_key: int
    index: int
    t_s: float
    axles: int
    bound_rel_s: float
    check_health: bool


@dataclass(frozen=True)
class EntryGratings:
    """First usable foot grating of each rail for one travel direction.

    ``columns`` (shape (r,)): their columns in the foot group; ``distance_m``: the shortest
    way from any of them to the array middle.
    """

    columns: np.ndarray
    distance_m: float


def entry_gratings(x_m: np.ndarray, rails: np.ndarray, usable: np.ndarray, x_mid_m: float,
                   direction: int) -> EntryGratings:
    """Entry gratings for travel towards ``+x`` (``direction`` 1) or ``-x`` (-1).

    Parameters
    ----------
    x_m, rails, usable : np.ndarray
        Position, rail and usability of every column of the foot group, shape (m,).
    x_mid_m : float
    direction : int
    """
    columns = []
    for rail in np.unique(rails[usable]):
        on_rail = np.flatnonzero(usable & (rails == rail))
        columns.append(on_rail[np.argmin(direction * x_m[on_rail])])
    columns = np.array(columns, dtype=np.int64)
    distance = float(np.min(direction * (x_mid_m - x_m[columns]))) if columns.size else 0.0
    return EntryGratings(columns, distance)


def least_travel_s(distance_m: np.ndarray, speed_mps: np.ndarray, accel_mps2: float,
                   max_speed_mps: float) -> np.ndarray:
    """Shortest time to cover ``distance_m`` from at most ``speed_mps`` (arrays of one
    shape, or numbers), speeding up by at most ``accel_mps2`` and never above
    ``max_speed_mps``, s (negative for a negative distance: covered that long ago at the
    top speed)."""
    distance = np.asarray(distance_m, dtype=float)
    top = distance / max_speed_mps
    ahead = np.where(distance > 0, distance, 1.0)  # the kinematics only where there is a way to go
    # u t + a t^2 / 2 = d, in the form that stays exact for small a
    accelerating = 2 * ahead / (speed_mps + np.sqrt(speed_mps * speed_mps + 2 * accel_mps2 * ahead))
    return np.where(distance > 0, np.maximum(accelerating, top), top)
