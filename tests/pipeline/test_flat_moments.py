"""Posterior updates from datasets' sufficient statistics equal updates from their samples."""

from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.flat.detector import GratingDatasets, datasets_by_grating, update_posteriors
from pipeline.flat.params import FlatParams
from pipeline.flat.posterior import GratingPosterior, column_moments
from pipeline.flat.proximity import outlier_mask
from pipeline.flat.state import FlatSiteState


def test_column_moments_skip_lost_samples_and_pad():
    rng = np.random.default_rng(7)
    short = rng.normal(size=(30, 3))
    long = rng.normal(size=(50, 2))
    short[[2, 9, 9], [0, 0, 2]] = np.nan
    long[:, 1] = np.nan  # a column with nothing left
    counts, sums, squares = column_moments([short, long])
    assert counts.tolist() == [28, 30, 29, 50, 0]
    columns = [short[:, j] for j in range(3)] + [long[:, 0]]
    for j, y in enumerate(columns):
        y = y[np.isfinite(y)]
        assert sums[j] == pytest.approx(y.sum(), rel=1e-12)
        assert squares[j] == pytest.approx(np.sum((y - y.mean()) ** 2), rel=1e-12)
    assert (sums[4], squares[4]) == (0.0, 0.0)


def test_pooled_update_equals_the_update_with_every_inlier_sample():
    rng = np.random.default_rng(8)
    groups = {"NF01": [rng.normal(0.2, 0.5, size=int(rng.integers(40, 90))) for _ in range(6)],
              "NF02": [rng.normal(-0.1, 0.4, size=60) for _ in range(2)]}
    groups["NF01"][4] = rng.normal(0.0, 4.0, size=70)  # a wide dataset: an outlier
    datasets = [y[:, None] for g in sorted(groups) for y in groups[g]]
    counts, sums, squares = column_moments(datasets)
    passage = GratingDatasets(sorted(groups), np.array([6, 2]), counts, sums, squares)
    earlier = GratingPosterior().updated(rng.normal(0.1, 0.5, size=500))
    state = FlatSiteState(site="test", layout_id=1, posteriors={"NF01": earlier})
    posteriors, outliers = update_posteriors(passage, state, FlatParams())
    assert outliers == {"NF01": 1, "NF02": 0}
    assert outlier_mask(groups["NF01"], FlatParams().outlier_proximity_fraction).tolist() == [
        i == 4 for i in range(6)]
    inliers = np.concatenate([y for i, y in enumerate(groups["NF01"]) if i != 4])
    expected = {"NF01": earlier.updated(inliers), "NF02": GratingPosterior().updated(np.concatenate(groups["NF02"]))}
    for gid, posterior in expected.items():
        for name in ("mu", "k", "alpha", "beta"):
            assert getattr(posteriors[gid], name) == pytest.approx(getattr(posterior, name), rel=1e-12)


def test_update_by_moments_refuses_what_no_dataset_has():
    with pytest.raises(ValueError, match="n > 0"):
        GratingPosterior().updated_by_moments(0.0, 1.0, 2.0)
    with pytest.raises(ValueError, match="squares >= 0"):
        GratingPosterior().updated_by_moments(5.0, 1.0, -1.0)
    with pytest.raises(ValueError, match="finite mean"):
        GratingPosterior().updated_by_moments(5.0, float("nan"), 1.0)


def test_datasets_from_known_moments_equal_those_summed_afresh():
    rng = np.random.default_rng(9)
    wheels = {(1, "left"): SimpleNamespace(grating_ids=("NF01", "NF02", "NF03")),
              (1, "right"): SimpleNamespace(grating_ids=("SF01", "SF02", "SF03")),
              (2, "left"): SimpleNamespace(grating_ids=("NF02", "NF03"))}
    normalised = {key: rng.normal(size=(40, len(w.grating_ids))) for key, w in wheels.items()}
    normalised[(2, "left")][:39, 1] = np.nan  # one sample left: not a dataset
    judged_early = {key: column_moments([normalised[key]]) for key in [(1, "right"), (2, "left")]}
    afresh = datasets_by_grating(normalised, wheels)
    reused = datasets_by_grating(normalised, wheels, judged_early)
    assert afresh.grating_ids == reused.grating_ids == ["NF01", "NF02", "NF03", "SF01", "SF02", "SF03"]
    assert afresh.sets_per_grating.tolist() == reused.sets_per_grating.tolist() == [1, 2, 1, 1, 1, 1]
    for name in ("counts", "sums", "squares"):
        np.testing.assert_array_equal(getattr(afresh, name), getattr(reused, name))
