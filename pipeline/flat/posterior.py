"""Normal-inverse-gamma posterior of one grating's normalised strain (thesis §5.2.2).

The normalised strain y of a grating is modelled as N(mu, sigma^2) with both parameters
unknown.  The joint posterior after data D is NIG(mu_n, k_n, alpha_n, beta_n):

    sigma^2 ~ IG(alpha_n, beta_n),   mu | sigma^2 ~ N(mu_n, sigma^2 / k_n)

and a new dataset of n samples (mean ybar, sum of squared deviations SS) updates it by the
conjugate rules of thesis Eq. 5.12:

    alpha' = alpha + n/2
    beta'  = beta + SS/2 + k n (ybar - mu)^2 / (2 (k + n))
    mu'    = (k mu + n ybar) / (k + n)
    k'     = k + n

Starting from the non-informative prior p(mu, sigma^2) ~ 1/sigma^2, which is the limit
(mu=0, k=0, alpha=-1/2, beta=0), the first update gives the thesis's Eq. 5.14.  The
posterior predictive of one new sample is Student-t with 2 alpha degrees of freedom,
location mu and scale sqrt(beta (k + 1) / (alpha k)).
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from pipeline.flat.stacking import ELEMENTWISE_SAMPLES, cache_sized_chunks

NON_INFORMATIVE_ALPHA = -0.5


class GratingPosterior(BaseModel):
    """NIG posterior of one grating; immutable, JSON-serialisable."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mu: float = Field(default=0.0, description="posterior mean of mu (microstrain)")
    k: float = Field(default=0.0, ge=0, description="effective number of samples behind mu")
    alpha: float = Field(default=NON_INFORMATIVE_ALPHA, ge=NON_INFORMATIVE_ALPHA,
                         description="inverse-gamma shape of sigma^2")
    beta: float = Field(default=0.0, ge=0, description="inverse-gamma scale of sigma^2 (microstrain^2)")

    @property
    def is_informative(self) -> bool:
        """True once the predictive distribution is proper (alpha > 0, k > 0, beta > 0)."""
        return self.alpha > 0 and self.k > 0 and self.beta > 0

    def updated(self, samples: np.ndarray) -> GratingPosterior:
        """Posterior after one more dataset.

        Parameters
        ----------
        samples : ndarray, shape (n,)
            Finite normalised strain samples (microstrain) of one dataset.
        """
        y = np.asarray(samples, dtype=float).ravel()
        if y.size == 0:
            return self
        if not np.all(np.isfinite(y)):
            raise ValueError("posterior update needs finite samples (drop NaN first)")
        ybar = float(np.mean(y))
        return self.updated_by_moments(float(y.size), ybar, float(np.sum((y - ybar) ** 2)))

    def updated_by_moments(self, n: float, mean: float, squares: float) -> GratingPosterior:
        """Posterior after one more dataset given by its sufficient statistics (Eq. 5.12 needs no more).

        Parameters
        ----------
        n : float
            Samples in the dataset (> 0).
        mean : float
            Their mean ybar (microstrain).
        squares : float
            Sum of their squared deviations from ``mean``, SS (microstrain^2, >= 0).
        """
        if not (n > 0 and squares >= 0 and math.isfinite(mean)):
            raise ValueError(f"posterior update needs n > 0, a finite mean and squares >= 0, got n={n}, "
                             f"mean={mean}, squares={squares}")
        k_new = self.k + n
        # Valid by construction (n > 0, squares >= 0): skip pydantic's validation, ~20 us a call.
        return GratingPosterior.model_construct(
            mu=(self.k * self.mu + n * mean) / k_new,
            k=k_new,
            alpha=self.alpha + n / 2.0,
            beta=self.beta + squares / 2.0 + self.k * n * (mean - self.mu) ** 2 / (2.0 * k_new),
        )

    def tempered(self, max_samples: float) -> GratingPosterior:
        """Down-weight old data so that it counts as at most ``max_samples`` samples.

        Raising the likelihood of the data behind the posterior to the power
        a = max_samples / k keeps the NIG form: k and beta scale by a and alpha's data part
        (alpha + 1/2) scales by a, mu is kept.  It lets the learned limits follow slow
        changes at a site instead of freezing after the first weeks.
        """
        if self.k <= max_samples:
            return self
        weight = max_samples / self.k
        return GratingPosterior.model_construct(
            mu=self.mu,
            k=self.k * weight,
            alpha=NON_INFORMATIVE_ALPHA + (self.alpha - NON_INFORMATIVE_ALPHA) * weight,
            beta=self.beta * weight,
        )

    def predictive(self) -> tuple[float, float, float]:
        """Posterior predictive Student-t of one new sample.

        Returns
        -------
        (df, loc, scale) : tuple of float
            Degrees of freedom, location (microstrain), scale (microstrain).
        """
        df, loc, scale = predictives([self])
        return float(df[0]), float(loc[0]), float(scale[0])


def predictives(posteriors: list[GratingPosterior]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:meth:`GratingPosterior.predictive` of several posteriors in one pass.

    Returns
    -------
    (df, loc, scale) : tuple of ndarray, each shape (len(posteriors),)
    """
    if not all(p.is_informative for p in posteriors):
        raise ValueError("posterior is not yet informative: update it with data first")
    mu, k, alpha, beta = np.array([(p.mu, p.k, p.alpha, p.beta) for p in posteriors], dtype=float).reshape(-1, 4).T
    return 2.0 * alpha, mu, np.sqrt(beta * (k + 1.0) / (alpha * k))


def column_moments(arrays: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sufficient statistics of the finite samples of every column of several arrays.

    Arrays with as many rows are stacked column-wise into the rows of cache-sized arrays
    and reduced along those contiguous rows, a few passes rather than a few calls per
    array; each column gets the same numbers, bit for bit, as alone.

    Parameters
    ----------
    arrays : list of ndarray, shape (n_i, m_i) each
        E.g. wheels' normalised strain (samples, gratings), NaN where not observed.

    Returns
    -------
    counts : ndarray of int, shape (sum m_i,)
        Finite samples of each column, the arrays' columns one after another.
    sums : ndarray, shape (sum m_i,)
        Their sum (0 for a column with none).
    squares : ndarray, shape (sum m_i,)
        Sum of their squared deviations from their mean (0 for a column with none).
    """
    ends = np.cumsum([0] + [a.shape[1] for a in arrays]).tolist()
    counts, sums, squares = np.zeros(ends[-1], dtype=int), np.zeros(ends[-1]), np.zeros(ends[-1])
    by_length: dict[int, list[int]] = {}
    for k, a in enumerate(arrays):
        by_length.setdefault(a.shape[0], []).append(k)
    for length, members in by_length.items():
        for chunk in cache_sized_chunks(members, [arrays[k].size for k in members], ELEMENTWISE_SAMPLES):
            rows = np.concatenate([arrays[k].T for k in chunk]) if len(chunk) > 1 else arrays[chunk[0]].T
            columns = np.concatenate([np.arange(ends[k], ends[k + 1]) for k in chunk])
            counts[columns], sums[columns], squares[columns] = row_moments(rows)
    return counts, sums, squares


def row_moments(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`column_moments` of the rows of one array, shape (n_rows, n), NaN where not observed.

    Returns counts, sums and squares, each of shape (n_rows,); each row's numbers depend on
    its own samples only (not on the other rows or the array's layout); ``rows`` is not modified.
    """
    lost = ~np.isfinite(rows)
    counts = rows.shape[1] - lost.sum(axis=1)
    centred = np.where(lost, 0.0, rows)  # a contiguous copy whatever the layout of rows
    sums = centred.sum(axis=1)
    centred -= (sums / np.maximum(counts, 1))[:, None]
    np.copyto(centred, 0.0, where=lost)
    return counts, sums, np.square(centred, out=centred).sum(axis=1)
