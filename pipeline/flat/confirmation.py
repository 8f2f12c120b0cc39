"""Local-defect confirmation (thesis §5.2.5) and grouping of hits into defects.

Noise crosses a Chauvenet limit on one grating at a time; a flat's impact loads the rail
under the wheel and is felt by the neighbouring gratings at the same moment.  Scanning the
anomaly masks of all gratings along time, every stretch where at least ``min_gratings``
gratings are anomalous together is one anomaly dataset that confirms a hit.  A defect
strikes the rail once per wheel revolution, so hits whose rolled distance differs by a
whole number of circumferences are the same defect.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Hit:
    """One confirmed impact on one wheel's rail.

    Attributes
    ----------
    sample : int
        Index (into the wheel's time axis) of the excitation time: the sample where the
        anomalous gratings' summed squared standardised strain peaks.
    start, stop : int
        Sample range [start, stop) of the anomaly dataset.
    gratings : tuple of int
        Indices of the gratings with an anomaly in that range, ascending.
    """

    sample: int
    start: int
    stop: int
    gratings: tuple[int, ...]


def confirm_hits(masks: np.ndarray, strain: np.ndarray, offsets: np.ndarray,
                 min_gratings: int, merge_gap: int, loc: np.ndarray | float = 0.0,
                 scale: np.ndarray | float = 1.0) -> list[Hit]:
    """Hits: stretches of time where at least ``min_gratings`` gratings are anomalous.

    Each grating's record is a segment of one common time axis: row g, column i of the
    inputs is time index ``offsets[g] + i``.

    Parameters
    ----------
    masks : ndarray of bool, shape (n_gratings, n_samples)
        Anomaly masks (exceedances with their neighbourhood).
    strain : ndarray, shape (n_gratings, n_samples)
        Normalised strain; NaN where not observed.  Its standardised value
        (strain - loc) / scale weighs the samples of a hit to place it, computed only at
        anomalous samples of confirmed stretches.
    offsets : ndarray of int, shape (n_gratings,)
        Common-axis index of each row's first sample (>= 0).
    min_gratings : int
        Gratings that must agree (thesis: 3).
    merge_gap : int
        Confirmed stretches closer than this many samples are one anomaly dataset
        (the two pivot impacts of one flat, its ringing).
    loc, scale : float or ndarray, shape (n_gratings,)
        Each row's predictive location and scale (defaults: ``strain`` is standardised).

    Returns
    -------
    list of Hit, in time order; sample indices on the common axis.
    """
    masks = np.asarray(masks, dtype=bool)
    if masks.ndim != 2 or masks.shape != np.shape(strain) or len(offsets) != masks.shape[0]:
        raise ValueError(f"masks {masks.shape}, strain {np.shape(strain)} and "
                         f"{len(offsets)} offsets do not match")
    grating, column = np.divmod(np.flatnonzero(masks), masks.shape[1])  # row-major, as np.nonzero; 2x faster
    if grating.size == 0:
        return []
    when = np.asarray(offsets)[grating] + column
    length = int(when.max()) + 1
    # Distinct gratings per time index: a grating's mask marks each of its times once.
    count = np.bincount(when, minlength=length)
    confirmed = count >= min_gratings
    if not confirmed.any():
        return []
    # Zeros of the mask's own type: concatenating Python [0] with it measured 50x slower.
    edge = np.zeros(1, dtype=np.int8)
    edges = np.diff(np.concatenate([edge, confirmed.view(np.int8), edge]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    if merge_gap > 0:
        # Stretches separated by at most merge_gap unconfirmed samples are one dataset.
        joined = starts[1:] - stops[:-1] <= merge_gap
        starts = starts[np.concatenate([[True], ~joined])]
        stops = stops[np.concatenate([~joined, [True]])]
    stretch = np.searchsorted(starts, when, side="right") - 1
    inside = (stretch >= 0) & (when < stops[np.maximum(stretch, 0)])
    rows, at = grating[inside], when[inside]
    standardised = (np.asarray(strain)[rows, column[inside]] - np.broadcast_to(loc, masks.shape[:1])[rows]
                    ) / np.broadcast_to(scale, masks.shape[:1])[rows]
    energy = np.bincount(at, weights=np.nan_to_num(standardised) ** 2, minlength=length)
    # Distinct (stretch, grating) pairs, sorted: each stretch's gratings ascending, in one pass
    # (a sort and a comparison, 4x faster than np.unique).
    pairs = np.sort(stretch[inside] * masks.shape[0] + rows)
    pairs = pairs[np.concatenate([pairs[:1] == pairs[:1], pairs[1:] != pairs[:-1]])]
    pair_stretch, pair_grating = np.divmod(pairs, masks.shape[0])
    first_pair = np.searchsorted(pair_stretch, np.arange(starts.size + 1)).tolist()
    pair_grating = pair_grating.tolist()
    hits = []
    for number, (start, stop) in enumerate(zip(starts.tolist(), stops.tolist())):
        gratings = tuple(pair_grating[first_pair[number]:first_pair[number + 1]])
        sample = start + int(np.argmax(energy[start:stop]))
        hits.append(Hit(sample=sample, start=start, stop=stop, gratings=gratings))
    return hits


def group_by_revolution(rolled_m: np.ndarray, circumference_m: float | tuple[float, float],
                        tolerance_m: float) -> list[list[int]]:
    """Group hits whose rolled distances differ by whole circumferences.

    Parameters
    ----------
    rolled_m : ndarray, shape (n_hits,)
        Distance (m) the wheel has rolled at each hit, from any fixed origin.
    circumference_m : float or (float, float)
        Rolling circumference pi * D (m), or the (shortest, longest) it may be when the
        diameter is not known.
    tolerance_m : float
        Allowed deviation (m) from a whole number (>= 1) of circumferences.

    Returns
    -------
    list of list of int
        Hit indices of each defect, defects ordered by their first hit, indices ascending.
    """
    # Plain floats: a wheel has a few hits, numpy's per-scalar cost would dominate.
    rolled = np.asarray(rolled_m, dtype=float).ravel().tolist()
    if not rolled:  # most wheels: nothing kept
        return []
    shortest, longest = np.broadcast_to(np.asarray(circumference_m, dtype=float), (2,)).tolist()
    n = len(rolled)
    defect_of = list(range(n))

    def root(i: int) -> int:
        while defect_of[i] != i:
            i = defect_of[i]
        return i

    for i in range(n):
        for j in range(i + 1, n):
            gap = abs(rolled[j] - rolled[i])
            turns = max(round(2.0 * gap / (shortest + longest)), 1)
            if turns * shortest - tolerance_m <= gap <= turns * longest + tolerance_m:
                a, b = sorted((root(i), root(j)))
                defect_of[b] = a
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(root(i), []).append(i)
    return sorted(groups.values(), key=lambda g: min(rolled[k] for k in g))
