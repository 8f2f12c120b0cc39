"""Chauvenet limits from the posterior predictive and anomaly masks (thesis §5.2.4).

Chauvenet's criterion rejects a sample of a set of N when fewer than half a sample of N
is expected that far out: the limits are the 0.25/N and 1 - 0.25/N quantiles (thesis
Eqs. 5.18-5.19).  The thesis takes them from a normal distribution; here they come from
the grating's posterior predictive Student-t, which also accounts for how well the
grating's mean and variance are known.
"""

from __future__ import annotations

import numpy as np
import scipy.special

from pipeline.flat.posterior import GratingPosterior


def chauvenet_half_widths(df: np.ndarray, scale: np.ndarray, sample_count: np.ndarray) -> np.ndarray:
    """Distance (microstrain) of both Chauvenet limits from the predictive location.

    Parameters
    ----------
    df, scale : ndarray, shape (n,)
        Student-t degrees of freedom and scale (microstrain) of n predictives.
    sample_count : ndarray of int, shape (n,)
        Samples N of each judged dataset (>= 1).
    """
    count = np.asarray(sample_count)
    if np.any(count < 1):
        raise ValueError(f"sample counts must be >= 1, got {count.min()}")
    # The Student-t is symmetric: one quantile gives both limits.
    return np.asarray(scale) * student_t_quantiles(df, 1.0 - 0.25 / count)


def student_t_quantiles(df: np.ndarray, probability: np.ndarray) -> np.ndarray:
    """Student-t quantiles ``scipy.special.stdtrit(df, probability)``, broadcast, once per distinct pair.

    stdtrit iterates per element (~1 us each); a passage's wheels share few degrees of
    freedom and sample counts, so the distinct pairs are a small fraction of the elements.
    """
    df, probability = np.broadcast_arrays(np.asarray(df, dtype=float), np.asarray(probability, dtype=float))
    if df.size == 0:
        return np.empty(df.shape)
    # A pair as one complex number (both parts exact): a 1-D unique, much cheaper than unique rows.
    pairs, inverse = np.unique(df.ravel() + 1j * probability.ravel(), return_inverse=True)
    return scipy.special.stdtrit(pairs.real, pairs.imag)[inverse].reshape(df.shape)


def chauvenet_limits(posterior: GratingPosterior, sample_count: int) -> tuple[float, float]:
    """Lower and upper Chauvenet limits (microstrain) for a dataset of ``sample_count`` samples."""
    df, loc, scale = posterior.predictive()
    half_width = float(chauvenet_half_widths(np.array([df]), np.array([scale]), np.array([sample_count]))[0])
    return loc - half_width, loc + half_width


def anomaly_mask(samples: np.ndarray, lower, upper, neighbourhood: int) -> np.ndarray:
    """Samples beyond the limits, widened by ``neighbourhood`` samples on each side.

    Parameters
    ----------
    samples : ndarray, shape (..., n)
        Normalised strain (microstrain), time along the last axis; NaN samples are never
        anomalous themselves.
    lower, upper : float or ndarray broadcastable to ``samples``
        Chauvenet limits (microstrain), e.g. shape (n_gratings, 1) for one row per grating.
    neighbourhood : int
        Half-width (samples) of the neighbourhood that belongs to an exceedance.

    Returns
    -------
    ndarray of bool, same shape as ``samples``
    """
    y = np.asarray(samples, dtype=float)
    with np.errstate(invalid="ignore"):
        beyond = (y < lower) | (y > upper)
    if neighbourhood <= 0 or not beyond.any():
        return beyond
    # Dilation by a flat window: sample i is marked when any of i - r .. i + r exceeds.  By
    # doubling: a mask covering radius c ORed with itself shifted by s <= c + 1 both ways
    # covers c + s, so radius r takes ~log2(r) rounds of byte-wide ORs (r = 5: three).
    marked = beyond
    covered = 0
    while covered < neighbourhood:
        step = min(covered + 1, neighbourhood - covered)
        wider = marked.copy()
        wider[..., step:] |= marked[..., :-step]
        wider[..., :-step] |= marked[..., step:]
        marked, covered = wider, covered + step
    return marked
