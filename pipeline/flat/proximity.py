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
import scipy.stats

from pipeline.flat.posterior import GratingPosterior

_GRID_POINTS = 512


def dataset_pdfs(datasets: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Posterior predictive PDF of every dataset on one common grid.

    Parameters
    ----------
    datasets : list of ndarray, each shape (n_i,), n_i >= 3
        Finite normalised strain samples (microstrain).

    Returns
    -------
    grid : ndarray, shape (512,)
        Strain values (microstrain).
    pdfs : ndarray, shape (len(datasets), 512)
        PDF values (1/microstrain).
    """
    params = []
    for i, y in enumerate(datasets):
        if np.asarray(y).size < 3:
            raise ValueError(f"dataset {i} has {np.asarray(y).size} samples; need >= 3")
        params.append(GratingPosterior().updated(y).predictive())
    df, loc, scale = (np.array(p) for p in zip(*params))
    # Cover every PDF to its 0.1 % tails.
    low = np.min(scipy.stats.t.ppf(0.001, df, loc, scale))
    high = np.max(scipy.stats.t.ppf(0.999, df, loc, scale))
    grid = np.linspace(low, high, _GRID_POINTS)
    pdfs = scipy.stats.t.pdf(grid[None, :], df[:, None], loc[:, None], scale[:, None])
    return grid, pdfs


def similarity_matrix(pdfs: np.ndarray) -> np.ndarray:
    """Pairwise PDF-overlap proximity, shape (n, n), ones on the diagonal.

    Parameters
    ----------
    pdfs : ndarray, shape (n, n_grid)
        PDFs sampled on one uniform grid.
    """
    shared = np.minimum(pdfs[:, None, :], pdfs[None, :, :]).sum(axis=2)
    covered = np.maximum(pdfs[:, None, :], pdfs[None, :, :]).sum(axis=2)
    return shared / covered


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
