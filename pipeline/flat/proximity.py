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

The shared area is integrated in closed form from the two CDFs (:func:`shared_areas`), not
summed on a grid: a 128-point grid spanning all of a grating's datasets put a narrow PDF
on few points, and its proximities were up to 0.025 off the numerical integral (median
4e-4 to 1.3e-3 on 8-car passages at 50 and 120 km/h); the closed form is within 8.5e-7 there
(200 pairs against ``scipy.integrate.quad`` at each speed) and takes 5.0 ms rather than 8.0 ms
for the 1344 datasets of such a passage.
"""

from __future__ import annotations

import numpy as np
import scipy.special

from pipeline.flat.posterior import column_moments

APPROXIMATED_MIN_DF = 30.0
"""Degrees of freedom from which :func:`student_t_cdf` uses the Peizer-Pratt normal
approximation (within 1.1e-5 of the exact CDF at 30, 5.3e-7 at 130) rather than
``scipy.special.stdtr`` (~0.25-0.5 us per value, 20x the approximation's cost)."""


def student_t_cdf(t: np.ndarray, df: np.ndarray) -> np.ndarray:
    """CDF of the standard Student-t, within 1.1e-5 of ``scipy.special.stdtr``.

    From ``APPROXIMATED_MIN_DF`` degrees of freedom it is the Peizer-Pratt normal
    approximation Phi(z), z = sign(t) (df - 2/3 + 1/(10 df)) sqrt(ln(1 + t^2/df) / (df - 5/6)),
    whose error falls as 1/df^2; below, the exact CDF.

    Parameters
    ----------
    t : ndarray, shape (..., n)
        Standardised values (x - loc) / scale, +-inf allowed.
    df : ndarray, shape (n,)
        Degrees of freedom (>= 1) of each column of ``t``.

    Returns
    -------
    ndarray, shape of ``t``
    """
    t, df = np.asarray(t, dtype=float), np.asarray(df, dtype=float)
    gain = np.square(df - 2.0 / 3.0 + 0.1 / df) / (df - 5.0 / 6.0)
    # log(1 + w) rather than log1p(w): 2.5x faster; its rounding moves Phi by < 1e-7 at df 130.
    z = np.square(t)
    z /= df
    z += 1.0
    np.log(z, out=z)
    z *= gain
    np.sqrt(z, out=z)
    np.copysign(z, t, out=z)
    cdf = scipy.special.ndtr(z, out=z)
    exact = np.flatnonzero(df < APPROXIMATED_MIN_DF)
    if exact.size:
        cdf[..., exact] = scipy.special.stdtr(df[exact], t[..., exact])
    return cdf


def shared_areas(df_a: np.ndarray, loc_a: np.ndarray, scale_a: np.ndarray,
                 df_b: np.ndarray, loc_b: np.ndarray, scale_b: np.ndarray) -> np.ndarray:
    """Area under min(f_a, f_b) of pairs of Student-t PDFs (0 disjoint, 1 identical).

    Between the points x1 < x2 where two unimodal PDFs cross, the narrower one is the
    larger, so the shared area is F_narrow(x1) + [F_wide(x2) - F_wide(x1)] + [1 - F_narrow(x2)].
    Two t PDFs of as many degrees of freedom cross at the roots of a quadratic (one at +-inf
    for equal scales); PDFs of different degrees of freedom are crossed as if both had their
    mean.  The sum is stationary in x1 and x2 where the PDFs cross, so that error enters to
    second order: against ``scipy.integrate.quad``, within 1e-6 with as many degrees of
    freedom (at 2 as at 130) or from 130 on, 2e-5 at 30 and 31, 1.5e-3 at 5 and 6, 2.4e-2 at
    2 and 3.  Pairs with equal locations and scales count as identical (1).

    Parameters
    ----------
    df_a, loc_a, scale_a, df_b, loc_b, scale_b : ndarray, shape (n,) each
        Degrees of freedom, locations (microstrain) and scales (microstrain, > 0) of the pairs' PDFs.

    Returns
    -------
    ndarray, shape (n,)
    """
    a_narrower = scale_a <= scale_b
    df_narrow, df_wide = np.where(a_narrower, df_a, df_b), np.where(a_narrower, df_b, df_a)
    scale_narrow = np.minimum(scale_a, scale_b)
    # In the narrow PDF's standard units u = (x - loc_n) / scale_n, with r = scale_n / scale_w <= 1
    # and d = |loc_w - loc_n| / scale_n (the area does not change when x is mirrored), two t PDFs
    # of nu degrees of freedom cross where (1 + u^2 / nu) rho = 1 + r^2 (u - d)^2 / nu,
    # rho = r^(2 / (nu + 1)): (rho - r^2) u^2 + 2 r^2 d u - r^2 d^2 - nu (1 - rho) = 0.
    r = scale_narrow / np.maximum(scale_a, scale_b)
    d = np.abs(loc_a - loc_b) / scale_narrow
    nu = 0.5 * (df_a + df_b)
    rr = np.square(r)
    rho_minus_1 = np.expm1(2.0 / (nu + 1.0) * np.log(r))  # <= 0
    quadratic = rho_minus_1 + (1.0 - rr)  # >= 0
    constant = nu * rho_minus_1 - rr * np.square(d)  # <= 0
    # The roots without cancellation: u1 = -(r^2 d + root) / quadratic <= 0 and u2 = the product
    # of the roots over u1 >= 0, so u1 <= u2.
    big = -(rr * d + np.sqrt(np.square(rr * d) - quadratic * constant))
    u = np.empty((2, r.size))
    with np.errstate(divide="ignore", invalid="ignore"):
        np.divide(big, quadratic, out=u[0])
        np.divide(constant, big, out=u[1])
    narrow_cdf = student_t_cdf(u, df_narrow)
    u -= d
    u *= r
    wide_cdf = student_t_cdf(u, df_wide)
    shared = narrow_cdf[0] + (wide_cdf[1] - wide_cdf[0]) + (1.0 - narrow_cdf[1])
    return np.where(np.isnan(shared), 1.0, shared)  # NaN only for equal locations and scales


def similarity_matrix(df: np.ndarray, loc: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Pairwise PDF-overlap proximity of Student-t PDFs, shared area over covered area.

    The PDFs' areas are 1, so the area either covers is 2 minus the shared one.

    Parameters
    ----------
    df, loc, scale : ndarray, shape (..., n)
        Degrees of freedom, locations and scales (> 0) of n PDFs (per leading index).

    Returns
    -------
    ndarray, shape (..., n, n)
        Symmetric, ones on the diagonal.
    """
    n = loc.shape[-1]
    upper, lower = np.triu_indices(n, 1)
    shared = shared_areas(*(p[..., rows].ravel() for rows in (upper, lower) for p in (df, loc, scale)))
    shared = shared.reshape(loc.shape[:-1] + upper.shape)
    similarity = np.ones(loc.shape + (n,))
    similarity[..., upper, lower] = similarity[..., lower, upper] = shared / (2.0 - shared)
    return similarity


def predictive_parameters(counts: np.ndarray, sums: np.ndarray, squares: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Posterior predictive Student-t of each dataset alone.

    From the non-informative prior, the predictive of a dataset of n samples (mean ybar,
    standard deviation s) is Student-t with n - 1 degrees of freedom, location ybar and
    scale s sqrt(1 + 1/n) (:class:`~pipeline.flat.posterior.GratingPosterior` after one update).

    Parameters
    ----------
    counts : ndarray of int, shape (n_sets,)
        Finite normalised strain samples of each dataset (>= 3).
    sums : ndarray, shape (n_sets,)
        Their sums (microstrain).
    squares : ndarray, shape (n_sets,)
        Sums of their squared deviations from their mean (microstrain^2); see
        :func:`~pipeline.flat.posterior.column_moments`.

    Returns
    -------
    (df, loc, scale) : tuple of ndarray, shape (n_sets,) each
        Scale in microstrain, at least 1e-12 (a constant dataset).
    """
    if np.any(counts < 3):
        raise ValueError(f"dataset {int(np.argmax(counts < 3))} has fewer than 3 samples")
    sizes = counts.astype(float)
    spread = np.sqrt(squares / (sizes - 1.0))
    return sizes - 1.0, sums / sizes, np.maximum(spread, 1e-12) * np.sqrt(1.0 + 1.0 / sizes)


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
    """:func:`outlier_mask` of every group of datasets, datasets of a group after one another.

    Groups with as many datasets are stacked into one similarity pass.

    Parameters
    ----------
    counts, sums, squares : ndarray, shape (n_sets,)
        As for :func:`predictive_parameters`, groups (gratings) in order.
    group_sizes : ndarray of int, shape (n_groups,)
        Datasets of each group, summing to n_sets.
    min_fraction_of_median : float

    Returns
    -------
    ndarray of bool, shape (n_sets,)
        True for outliers; never in a group of fewer than 3 datasets.
    """
    group_sizes = np.asarray(group_sizes, dtype=int)
    outliers = np.zeros(counts.size, dtype=bool)
    if not np.any(group_sizes >= 3):
        return outliers
    predictive = predictive_parameters(counts, sums, squares)
    first = (np.cumsum(group_sizes) - group_sizes).tolist()
    by_size: dict[int, list[int]] = {}
    for g, n in enumerate(group_sizes.tolist()):
        if n >= 3:
            by_size.setdefault(n, []).append(first[g])
    for n, starts in by_size.items():
        rows = (np.array(starts)[:, None] + np.arange(n)[None, :]).ravel()
        similarity = similarity_matrix(*(p[rows].reshape(len(starts), n) for p in predictive))
        medoid = np.argmax(similarity.sum(axis=-2), axis=-1)
        to_medoid = similarity[np.arange(len(starts)), medoid]
        outliers[rows] = (to_medoid < min_fraction_of_median * np.median(to_medoid, axis=-1, keepdims=True)).ravel()
    return outliers
