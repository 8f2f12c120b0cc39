"""Outlier datasets by PDF overlap (thesis §5.2.3, Eqs. 5.16-5.17).

Each dataset (one wheel's normalised strain at one grating) gets its own posterior
predictive PDF from the non-informative prior.  The proximity of two datasets is the area
the two PDF curves share divided by the area either covers (A2 / (A1 + A2 + A3) of thesis
Fig. 5.7): 1 for identical PDFs, 0 for disjoint ones.

The thesis calls datasets with a low column mean of the similarity matrix outliers.  That
mean is robust only while outliers are rare: with four wheels on a rail, two of them flat,
the flat datasets' means are not much lower than the healthy ones'.  Here the reference is
the medoid (the dataset with the largest summed proximity, i.e. the most typical one), and
a dataset is an outlier when its proximity to the medoid is low compared with the others'
(a wheel whose flat widened the distribution, a noisy read-out).  Outliers are kept out of
the posterior update.
"""

from __future__ import annotations

import numpy as np
import scipy.special

_GRID_POINTS = 128


def _student_t_pdf(x: np.ndarray, df: np.ndarray, loc: np.ndarray, scale: np.ndarray) -> np.ndarray:
    z = (x - loc) / scale
    log_norm = (scipy.special.gammaln((df + 1) / 2) - scipy.special.gammaln(df / 2)
                - 0.5 * np.log(df * np.pi) - np.log(scale))
    return np.exp(log_norm - (df + 1) / 2 * np.log1p(z * z / df))


def dataset_pdfs(datasets: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Posterior predictive PDF of every dataset on one common grid.

    From the non-informative prior, the predictive of dataset i (n samples, mean ybar,
    standard deviation s) is Student-t with n - 1 degrees of freedom, location ybar and
    scale s sqrt(1 + 1/n) (:class:`~pipeline.flat.posterior.GratingPosterior` after one
    update).

    Parameters
    ----------
    datasets : list of ndarray, each shape (n_i,), n_i >= 3
        Finite normalised strain samples (microstrain).

    Returns
    -------
    grid : ndarray, shape (128,)
        Strain values (microstrain).
    pdfs : ndarray, shape (len(datasets), 128)
        PDF values (1/microstrain).
    """
    counts = np.array([np.asarray(y).size for y in datasets])
    if np.any(counts < 3):
        raise ValueError(f"dataset {int(np.argmax(counts < 3))} has fewer than 3 samples")
    samples = np.concatenate([np.asarray(y, dtype=float).ravel() for y in datasets])
    offsets = np.concatenate([[0], np.cumsum(counts)[:-1]])
    sizes = counts.astype(float)
    loc = np.add.reduceat(samples, offsets) / sizes
    squares = np.add.reduceat((samples - np.repeat(loc, counts)) ** 2, offsets)
    spread = np.sqrt(squares / (sizes - 1.0))
    df = sizes - 1.0
    scale = np.maximum(spread, 1e-12) * np.sqrt(1.0 + 1.0 / sizes)
    # Cover every PDF to its 0.1 % tails.
    reach = scale * scipy.special.stdtrit(df, 0.999)
    grid = np.linspace(np.min(loc - reach), np.max(loc + reach), _GRID_POINTS)
    pdfs = _student_t_pdf(grid[None, :], df[:, None], loc[:, None], scale[:, None])
    return grid, pdfs


def similarity_matrix(pdfs: np.ndarray) -> np.ndarray:
    """Pairwise PDF-overlap proximity, shape (n, n), ones on the diagonal.

    Parameters
    ----------
    pdfs : ndarray, shape (n, n_grid)
        PDFs sampled on one uniform grid.
    """
    shared = np.minimum(pdfs[:, None, :], pdfs[None, :, :]).sum(axis=2)
    area = pdfs.sum(axis=1)
    # max(p, q) = p + q - min(p, q)
    return shared / (area[:, None] + area[None, :] - shared)


def outlier_mask(datasets: list[np.ndarray], min_fraction_of_median: float) -> np.ndarray:
    """Datasets whose proximity to the medoid is below a fraction of the median proximity.

    Parameters
    ----------
    datasets : list of ndarray
        The datasets of one grating in one passage.
    min_fraction_of_median : float
        A dataset is an outlier when its proximity to the medoid dataset is below this
        fraction of the median of all datasets' proximities to the medoid.

    Returns
    -------
    ndarray of bool, shape (len(datasets),)
        True for outliers.  With fewer than 3 datasets nothing can be called an outlier.
    """
    n = len(datasets)
    if n < 3:
        return np.zeros(n, dtype=bool)
    _, pdfs = dataset_pdfs(datasets)
    similarity = similarity_matrix(pdfs)
    to_medoid = similarity[int(np.argmax(similarity.sum(axis=0)))]
    return to_medoid < min_fraction_of_median * np.median(to_medoid)
