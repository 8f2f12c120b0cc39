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
import scipy.spatial.distance
import scipy.special

from pipeline.flat.chauvenet import student_t_quantiles
from pipeline.flat.posterior import column_moments

_GRID_POINTS = 128


def _student_t_pdf(x: np.ndarray, df: np.ndarray, loc: np.ndarray, scale: np.ndarray) -> np.ndarray:
    log_norm = (scipy.special.gammaln((df + 1) / 2) - scipy.special.gammaln(df / 2)
                - 0.5 * np.log(df * np.pi) - np.log(scale))
    # exp(log_norm - (df + 1) / 2 log(1 + z^2 / df)), z = (x - loc) / scale, in one buffer.  log of
    # 1 + w rather than log1p(w): 2.5x faster, and the rounding of 1 + w moves the PDF by at most
    # ~1e-16 (df + 1) relative, far below anything the proximity ranking could resolve.
    pdf = np.subtract(x, loc)
    np.square(pdf, out=pdf)
    pdf *= 1.0 / (df * np.square(scale))
    pdf += 1.0
    np.log(pdf, out=pdf)
    pdf *= (df + 1) / 2
    np.subtract(log_norm, pdf, out=pdf)
    return np.exp(pdf, out=pdf)


def dataset_pdfs(counts: np.ndarray, sums: np.ndarray, squares: np.ndarray,
                 group_sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Posterior predictive PDF of every dataset, on one grid per group of datasets.

    From the non-informative prior, the predictive of dataset i (n samples, mean ybar,
    standard deviation s) is Student-t with n - 1 degrees of freedom, location ybar and
    scale s sqrt(1 + 1/n) (:class:`~pipeline.flat.posterior.GratingPosterior` after one
    update).  All groups (gratings) are computed in one pass; each group's grid covers its
    own datasets only, so a group's PDFs do not depend on the other groups.

    Parameters
    ----------
    counts : ndarray of int, shape (n_sets,)
        Finite normalised strain samples of each dataset (>= 3), datasets of a group
        (grating) after one another, groups in order.
    sums : ndarray, shape (n_sets,)
        Their sums (microstrain).
    squares : ndarray, shape (n_sets,)
        Sums of their squared deviations from their mean (microstrain^2); see
        :func:`~pipeline.flat.posterior.column_moments`.
    group_sizes : ndarray of int, shape (n_groups,)
        Datasets of each group (>= 1), summing to n_sets.

    Returns
    -------
    grids : ndarray, shape (n_groups, 128)
        Strain values (microstrain) of each group's grid.
    pdfs : ndarray, shape (n_sets, 128)
        PDF values (1/microstrain), datasets in order, each on its group's grid.
    """
    if np.any(counts < 3):
        raise ValueError(f"dataset {int(np.argmax(counts < 3))} has fewer than 3 samples")
    sizes = counts.astype(float)
    loc = sums / sizes
    spread = np.sqrt(squares / (sizes - 1.0))
    df = sizes - 1.0
    scale = np.maximum(spread, 1e-12) * np.sqrt(1.0 + 1.0 / sizes)
    # Cover every PDF of the group to its 0.1 % tails.
    reach = scale * student_t_quantiles(df, 0.999)
    first = np.concatenate([[0], np.cumsum(group_sizes)[:-1]]).astype(int)
    grids = np.linspace(np.minimum.reduceat(loc - reach, first), np.maximum.reduceat(loc + reach, first),
                        _GRID_POINTS, axis=-1)
    owner = np.repeat(np.arange(len(group_sizes)), group_sizes)
    pdfs = _student_t_pdf(grids[owner], df[:, None], loc[:, None], scale[:, None])
    return grids, pdfs


def similarity_matrix(pdfs: np.ndarray) -> np.ndarray:
    """Pairwise PDF-overlap proximity, shape (..., n, n), ones on the diagonal.

    Parameters
    ----------
    pdfs : ndarray, shape (..., n, n_grid)
        PDFs sampled on one uniform grid (per leading index).
    """
    n, n_grid = pdfs.shape[-2:]
    area = pdfs.sum(axis=-1)
    # min(p, q) = (p + q - |p - q|) / 2: the shared area from the L1 distance of every pair, one
    # C loop per group (scipy's cdist; 1.3x faster than numpy's pairwise minimum and sum).
    distance = np.stack([scipy.spatial.distance.cdist(group, group, "cityblock")
                         for group in pdfs.reshape(-1, n, n_grid)]).reshape(pdfs.shape[:-1] + (n,))
    total = area[..., :, None] + area[..., None, :]
    shared = (total - distance) / 2.0
    # max(p, q) = p + q - min(p, q)
    return shared / (total - shared)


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
    return outlier_masks([datasets], min_fraction_of_median)[0]


def outlier_masks(groups: list[list[np.ndarray]], min_fraction_of_median: float) -> list[np.ndarray]:
    """:func:`outlier_mask` of every group (grating) at once (:func:`dataset_outliers`).

    Returns
    -------
    list of ndarray of bool, one per group, shape (len(group),)
    """
    sizes = [len(group) for group in groups]
    datasets = [np.asarray(y, dtype=float).reshape(-1, 1) for group in groups for y in group]
    counts, sums, squares = column_moments(datasets)
    outliers = dataset_outliers(counts, sums, squares, np.array(sizes, dtype=int), min_fraction_of_median)
    return np.split(outliers, np.cumsum(sizes)[:-1])


def dataset_outliers(counts: np.ndarray, sums: np.ndarray, squares: np.ndarray, group_sizes: np.ndarray,
                     min_fraction_of_median: float) -> np.ndarray:
    """:func:`outlier_mask` of every group of datasets laid out as for :func:`dataset_pdfs`.

    Groups with as many datasets are stacked into one similarity pass.

    Returns
    -------
    ndarray of bool, shape (n_sets,)
        True for outliers; never in a group of fewer than 3 datasets.
    """
    group_sizes = np.asarray(group_sizes, dtype=int)
    outliers = np.zeros(counts.size, dtype=bool)
    if not np.any(group_sizes >= 3):
        return outliers
    # Each group's grid and PDFs depend on its own datasets only: the small groups come along unused.
    _, pdfs = dataset_pdfs(counts, sums, squares, group_sizes[group_sizes > 0])
    first = (np.cumsum(group_sizes) - group_sizes).tolist()
    by_size: dict[int, list[int]] = {}
    for g, n in enumerate(group_sizes.tolist()):
        if n >= 3:
            by_size.setdefault(n, []).append(first[g])
    for n, starts in by_size.items():
        rows = (np.array(starts)[:, None] + np.arange(n)[None, :]).ravel()
        # Usually every grating has as many datasets (its rail's wheels): all PDFs in order, no copy.
        similarity = similarity_matrix((pdfs if rows.size == len(pdfs) else pdfs[rows]).reshape(len(starts), n, -1))
        medoid = np.argmax(similarity.sum(axis=-2), axis=-1)
        to_medoid = similarity[np.arange(len(starts)), medoid]
        outliers[rows] = (to_medoid < min_fraction_of_median * np.median(to_medoid, axis=-1, keepdims=True)).ravel()
    return outliers
