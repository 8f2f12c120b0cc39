"""Chauvenet limits from the posterior predictive and anomaly masks (thesis §5.2.4).

Chauvenet's criterion rejects a sample of a set of N when fewer than half a sample of N
is expected that far out: the limits are the 0.25/N and 1 - 0.25/N quantiles (thesis
Eqs. 5.18-5.19).  The thesis takes them from a normal distribution; here they come from
the grating's posterior predictive Student-t, which also accounts for how well the
grating's mean and variance are known.
"""

from __future__ import annotations

import numpy as np
import scipy.ndimage
import scipy.stats

from pipeline.flat.posterior import GratingPosterior


def chauvenet_limits(posterior: GratingPosterior, sample_count: int) -> tuple[float, float]:
    """Lower and upper Chauvenet limits (microstrain) for a dataset of ``sample_count`` samples."""
    if sample_count < 1:
        raise ValueError(f"sample_count must be >= 1, got {sample_count}")
    df, loc, scale = posterior.predictive()
    tail = 0.25 / sample_count
    lower, upper = scipy.stats.t.ppf([tail, 1.0 - tail], df, loc, scale)
    return float(lower), float(upper)


def anomaly_mask(samples: np.ndarray, lower: float, upper: float, neighbourhood: int) -> np.ndarray:
    """Samples beyond the limits, widened by ``neighbourhood`` samples on each side.

    Parameters
    ----------
    samples : ndarray, shape (n,)
        Normalised strain (microstrain); NaN samples are never anomalous themselves.
    lower, upper : float
        Chauvenet limits (microstrain).
    neighbourhood : int
        Half-width (samples) of the neighbourhood that belongs to an exceedance.

    Returns
    -------
    ndarray of bool, shape (n,)
    """
    y = np.asarray(samples, dtype=float)
    with np.errstate(invalid="ignore"):
        beyond = (y < lower) | (y > upper)
    if neighbourhood <= 0 or not beyond.any():
        return beyond
    structure = np.ones(2 * neighbourhood + 1, dtype=bool)
    return scipy.ndimage.binary_dilation(beyond, structure=structure)
