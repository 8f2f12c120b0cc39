"""The wheel's periodic anomaly background: what an out-of-round wheel adds all along its path.

A flat strikes the rail once per revolution: an isolated impact, a few centimetres of
rolling plus the rail's ringing.  A polygon (or any out-of-roundness whose wavelength is
below the high-pass cut-off) forces the rail periodically, n times per revolution, so its
anomaly is there wherever the wheel is over the array: a strong order-20 polygon is
anomalous on every grating under the wheel and confirms one "hit" that lasts the whole
passage.  The level the wheel's anomaly keeps most of the time, the median over its path
of the largest excursion across gratings, is that periodic background; an impact covers a
small fraction of the path and does not move the median.  A hit is an impact only when it
stands clearly above that background (:attr:`~pipeline.flat.params.FlatParams.min_peak_over_background`).
"""

from __future__ import annotations

import numpy as np


def periodic_background_ue(centred_ue: np.ndarray, offsets: np.ndarray, min_gratings: int) -> float:
    """Median over the wheel's path of its largest anomaly across gratings (microstrain).

    Parameters
    ----------
    centred_ue : ndarray, shape (n_gratings, n_samples)
        Normalised strain minus each grating's predictive location, microstrain; NaN where
        not observed (outside the grating's own zone, lost samples).
    offsets : ndarray of int, shape (n_gratings,)
        Common-axis index of each row's first sample (>= 0), as for
        :func:`pipeline.flat.confirmation.confirm_hits`.
    min_gratings : int
        Only times at which at least this many gratings observe the wheel count (where a hit
        could be confirmed at all).

    Returns
    -------
    float
        The background (microstrain); NaN when no time has ``min_gratings`` gratings.
    """
    return periodic_backgrounds_ue(centred_ue, offsets, [np.shape(centred_ue)[0]], min_gratings)[0]


def periodic_backgrounds_ue(centred_ue: np.ndarray, offsets: np.ndarray, sizes: list[int],
                            min_gratings: int) -> list[float]:
    """:func:`periodic_background_ue` of several wheels whose gratings are consecutive rows of one array.

    Each wheel's time axis is laid after the previous one's, so all wheels are reduced in
    one pass; each gets the same number as alone.

    Parameters
    ----------
    centred_ue : ndarray, shape (n_rows, n_samples)
        As for :func:`periodic_background_ue`, the wheels' rows one after another (NaN padded).
    offsets : ndarray of int, shape (n_rows,)
        Each row's first sample on its own wheel's axis (>= 0).
    sizes : list of int
        Rows of each wheel, summing to n_rows.
    min_gratings : int

    Returns
    -------
    list of float, one per wheel.
    """
    centred_ue = np.asarray(centred_ue, dtype=float)
    n_rows, n_samples = centred_ue.shape
    offsets = np.asarray(offsets, dtype=int)
    if offsets.shape != (n_rows,) or sum(sizes) != n_rows or (n_rows and offsets.min() < 0):
        raise ValueError(f"need {n_rows} non-negative offsets in wheels of {sizes} rows, got {offsets.tolist()}")
    first = np.cumsum([0] + list(sizes)).tolist()
    lengths = [int(offsets[r0:r1].max()) + n_samples if r1 > r0 else 0 for r0, r1 in zip(first[:-1], first[1:])]
    bases = np.cumsum([0] + lengths).tolist()
    finite = np.isfinite(centred_ue)
    when = (np.repeat(bases[:-1], sizes) + offsets)[:, None] + np.arange(n_samples)[None, :]
    observed = np.bincount(when[finite], minlength=bases[-1]) >= min_gratings
    largest = np.full(bases[-1], -np.inf)
    # One unbuffered scatter-maximum of every observed sample onto its time (a NaN-padded
    # (n_gratings, length) array and nanmax was 5x slower than a loop over rows, this is faster still).
    np.maximum.at(largest, when[finite], np.abs(centred_ue[finite]))
    backgrounds = []
    for b0, b1 in zip(bases[:-1], bases[1:]):
        # np.median's value by one sort, without its ~50 us of per-call overhead.
        ordered = np.sort(largest[b0:b1][observed[b0:b1]])
        half = ordered.size // 2
        backgrounds.append(float("nan") if not ordered.size else
                           float(ordered[half] if ordered.size % 2 else (ordered[half - 1] + ordered[half]) / 2.0))
    return backgrounds
