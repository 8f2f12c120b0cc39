"""Bogies and vehicles from the spacing of consecutive axles.

Bogie wheelbases are the shortest axle gaps of a train (1.83-2.5 m); the gaps between
bogies alternate between the long one inside a vehicle (bogie centres minus wheelbase)
and the shorter one across a coupling.  Vehicles are consecutive bogie pairs from the
front, accepted only when that alternation holds; otherwise the grouping is left open.
"""

from __future__ import annotations

import numpy as np


def axle_positions_m(t_s: np.ndarray, speed_mps: np.ndarray) -> np.ndarray:
    """Distance of every axle behind the leading one, m, from pass times and speeds.

    The gap between axles k and k+1 is their time difference times their mean speed,
    which stays right for a train that speeds up or brakes.
    """
    gaps = np.diff(t_s) * 0.5 * (speed_mps[1:] + speed_mps[:-1])
    return np.concatenate([[0.0], np.cumsum(gaps)])


def group_axles(positions_m: np.ndarray, tolerance: float,
                axles_per_vehicle: int | None = None) -> list[tuple[int, int]] | None:
    """Vehicle number and axle-in-vehicle (both from 1) of every axle.

    Parameters
    ----------
    positions_m : np.ndarray
        Axle positions behind the leading axle, m, shape (n,), increasing.
    tolerance : float
        Gaps within ``(1 + tolerance)`` times the shortest gap are bogie wheelbases.
    axles_per_vehicle : int, optional
        Known from ``train.json``: then axles are simply counted off.

    Returns
    -------
    list of (vehicle, axle_in_vehicle) or None
        None when the spacing does not show a regular two-bogie pattern.
    """
    n = positions_m.size
    if axles_per_vehicle is not None:
        return [(k // axles_per_vehicle + 1, k % axles_per_vehicle + 1) for k in range(n)]
    if n < 4:
        return None
    gaps = np.diff(positions_m)
    in_bogie = gaps <= gaps.min() * (1 + tolerance)
    bogies: list[list[int]] = [[0]]
    for k, joined in enumerate(in_bogie):
        if joined:
            bogies[-1].append(k + 1)
        else:
            bogies.append([k + 1])
    if len(bogies) % 2 or len({len(b) for b in bogies}) != 1 or len(bogies[0]) < 2:
        return None
    between = np.array([positions_m[b[0]] - positions_m[a[-1]] for a, b in zip(bogies, bogies[1:])])
    inside, across = between[0::2], between[1::2]
    if across.size and inside.min() <= across.max():
        return None
    out: list[tuple[int, int]] = []
    for v in range(len(bogies) // 2):
        axles = bogies[2 * v] + bogies[2 * v + 1]
        out.extend((v + 1, j + 1) for j in range(len(axles)))
    return out
