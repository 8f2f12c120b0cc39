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
    centred_ue = np.asarray(centred_ue, dtype=float)
    n_gratings, n_samples = centred_ue.shape
    offsets = np.asarray(offsets, dtype=int)
    if offsets.shape != (n_gratings,) or (n_gratings and offsets.min() < 0):
        raise ValueError(f"need {n_gratings} non-negative offsets, got {offsets.tolist()}")
    if n_gratings == 0:
        return float("nan")
    length = int(offsets.max()) + n_samples
    finite = np.isfinite(centred_ue)
    when = offsets[:, None] + np.arange(n_samples)[None, :]
    observed = np.bincount(when[finite], minlength=length) >= min_gratings
    if not observed.any():
        return float("nan")
    largest = np.full(length, -np.inf)
    # One unbuffered scatter-maximum of every observed sample onto its time (a NaN-padded
    # (n_gratings, length) array and nanmax was 5x slower than a loop over rows, this is faster still).
    np.maximum.at(largest, when[finite], np.abs(centred_ue[finite]))
    # np.median's value by one sort, without its ~50 us of per-call overhead.
    ordered = np.sort(largest[observed])
    half = ordered.size // 2
    return float(ordered[half] if ordered.size % 2 else (ordered[half - 1] + ordered[half]) / 2.0)
