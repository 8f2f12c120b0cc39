"""Unit tests of the flat detector's steps against hand-computable cases."""

import numpy as np
import pytest
import scipy.integrate
import scipy.ndimage
import scipy.signal
import scipy.special
import scipy.stats

from pipeline.flat.background import periodic_background_ue, periodic_backgrounds_ue
from pipeline.flat.chauvenet import anomaly_mask, chauvenet_limits, student_t_quantiles
from pipeline.flat.confirmation import confirm_hits, group_by_revolution
from pipeline.flat.posterior import GratingPosterior
from pipeline.flat.proximity import outlier_mask, shared_areas, similarity_matrix, student_t_cdf
from pipeline.flat.smoothing import (half_gain_frequency_hz, impulse_response_half_length, passes_for_cutoff,
                                     passes_for_wavelength, repeated_savgol_periodic, savgol_response)


# --------------------------------------------------------------------------- smoothing
def _iterated_savgol(x, passes, mode):
    for _ in range(passes):
        x = scipy.signal.savgol_filter(x, 5, 2, mode=mode, axis=0)
    return x


def test_composed_savgol_equals_iterated_wrap_passes():
    x = np.random.default_rng(1).normal(size=(600, 3)).cumsum(axis=0)
    expected = _iterated_savgol(x, 200, "wrap")
    np.testing.assert_allclose(repeated_savgol_periodic(x, 200), expected, atol=1e-10, rtol=0)


def test_passes_per_column_filter_each_column_as_alone():
    # prepare_wheels filters wheels of different speeds (passes) in one stack.
    x = np.random.default_rng(3).normal(size=(576, 4)).cumsum(axis=0)
    passes = np.array([339460, 12, 339460, 500])
    together = repeated_savgol_periodic(np.asfortranarray(x), passes)
    for j, m in enumerate(passes.tolist()):
        assert np.array_equal(together[:, j], repeated_savgol_periodic(x[:, j], m))
    with pytest.raises(ValueError, match="one count per column"):
        repeated_savgol_periodic(x, passes[:3])
    with pytest.raises(ValueError, match="passes must be >= 1"):
        repeated_savgol_periodic(x, np.array([1, 0, 2, 3]))


def test_circular_filter_of_a_segment_is_exact_away_from_its_ends():
    # The detector filters segments circularly and uses only rows further than the
    # impulse response from the ends: there it matches the plain iterated passes.
    x = np.random.default_rng(2).normal(size=1500).cumsum()
    passes = 300
    expected = _iterated_savgol(x, passes, "interp")
    got = repeated_savgol_periodic(x, passes)
    half = impulse_response_half_length(passes)
    jump = abs(x[-1] - x[0])  # the wrap joins the two ends with this step
    judged = slice(half, -half)
    assert np.abs(got[judged] - expected[judged]).max() < 0.01 * jump
    deep = slice(half + 60, -half - 60)
    np.testing.assert_allclose(got[deep], expected[deep], atol=1e-9 * jump, rtol=0)


def test_one_pass_response_is_the_kernel_spectrum():
    omega = np.linspace(0, np.pi, 7)
    kernel = np.array([-3, 12, 17, 12, -3]) / 35
    _, spectrum = scipy.signal.freqz(kernel, worN=omega)
    # freqz centres the kernel at sample 0; shift by two samples to the symmetric centre.
    np.testing.assert_allclose(savgol_response(omega), (spectrum * np.exp(2j * omega)).real, atol=1e-12)


def test_thesis_500_passes_cut_at_285_hz_and_cutoff_inverts():
    assert half_gain_frequency_hz(500, 5000.0) == pytest.approx(284, abs=2)
    m = passes_for_cutoff(100.0, 5000.0)
    assert half_gain_frequency_hz(m, 5000.0) == pytest.approx(100.0, rel=1e-3)
    # measured half gain of the exact response, not the quartic approximation
    omega = 2 * np.pi * 100.0 / 5000.0
    assert savgol_response(omega) ** m == pytest.approx(0.5, abs=0.01)


def test_spatial_cutoff_scales_passes_with_speed():
    slow = passes_for_wavelength(10 / 3.6, 5000.0, 0.3)
    fast = passes_for_wavelength(50 / 3.6, 5000.0, 0.3)
    # w_half ~ m^(-1/4) and w_half ~ v, so m ~ v^-4
    assert slow / fast == pytest.approx(5.0**4, rel=1e-3)


# --------------------------------------------------------------------------- posterior
def test_sequential_updates_equal_one_batch_update():
    rng = np.random.default_rng(3)
    parts = [rng.normal(2.0, 0.7, size=n) for n in (40, 7, 120)]
    sequential = GratingPosterior()
    for part in parts:
        sequential = sequential.updated(part)
    batch = GratingPosterior().updated(np.concatenate(parts))
    for name in ("mu", "k", "alpha", "beta"):
        assert getattr(sequential, name) == pytest.approx(getattr(batch, name), rel=1e-12)


def test_first_update_is_the_closed_form_of_eq_5_14():
    y = np.array([1.0, 2.0, 4.0, 5.0])
    post = GratingPosterior().updated(y)
    assert post.mu == 3.0 and post.k == 4
    assert post.alpha == pytest.approx((4 - 1) / 2)
    assert post.beta == pytest.approx(np.sum((y - 3.0) ** 2) / 2)  # (n-1) s^2 / 2 = 5
    df, loc, scale = post.predictive()
    # predictive of a new sample: t_{n-1}(ybar, s sqrt(1 + 1/n))
    assert (df, loc) == (3.0, 3.0)
    assert scale == pytest.approx(np.std(y, ddof=1) * np.sqrt(1 + 1 / 4))


def test_tempering_keeps_mean_and_variance_and_caps_the_count():
    post = GratingPosterior().updated(np.random.default_rng(4).normal(1.0, 2.0, size=5000))
    capped = post.tempered(500)
    assert capped.k == pytest.approx(500) and capped.mu == post.mu
    # the data's variance estimate SS / n = beta / (alpha + 1/2) is kept exactly
    assert capped.beta / (capped.alpha + 0.5) == pytest.approx(post.beta / (post.alpha + 0.5), rel=1e-12)
    assert post.tempered(10_000) is post


def test_uninformative_posterior_refuses_a_predictive():
    with pytest.raises(ValueError, match="not yet informative"):
        GratingPosterior().predictive()


def test_nan_samples_are_refused():
    with pytest.raises(ValueError, match="finite"):
        GratingPosterior().updated(np.array([1.0, np.nan, 2.0]))


# --------------------------------------------------------------------------- proximity
def _quad_shared_area(df_a, loc_a, scale_a, df_b, loc_b, scale_b):
    def smaller(x):
        return min(scipy.stats.t.pdf(x, df_a, loc_a, scale_a), scipy.stats.t.pdf(x, df_b, loc_b, scale_b))
    edges = sorted({loc_a, loc_b})
    reach = 10 * max(scale_a, scale_b)
    bounds = [-np.inf, edges[0] - reach, *edges, edges[-1] + reach, np.inf]
    return sum(scipy.integrate.quad(smaller, a, b, limit=400, epsabs=1e-13, epsrel=1e-11)[0]
               for a, b in zip(bounds[:-1], bounds[1:]))


@pytest.mark.parametrize("df_a, loc_a, scale_a, df_b, loc_b, scale_b, tolerance", [
    (134, 0.10, 0.50, 150, 0.30, 0.55, 1e-6),  # typical: two wheels' datasets at one grating
    (134, 0.00, 0.50, 134, 0.00, 1.70, 1e-6),  # a wide one on the same location
    (200, -1.0, 0.20, 180, 0.40, 0.90, 1e-6),  # a narrow one in the wide one's flank
    (40, 0.00, 1.00, 40, 3.00, 1.00, 1e-5),  # equal scales: one crossing, at the middle
    (30, 0.00, 1.00, 31, 0.80, 2.50, 1e-4),
    (2, 0.00, 1.00, 2, 1.50, 3.00, 1e-6),  # equal degrees of freedom cross exactly, however few
    (5, 0.00, 1.00, 6, 0.50, 1.80, 3e-3),  # few and different: crossed at their mean
])
def test_shared_area_of_two_t_pdfs_is_the_integral_of_their_minimum(df_a, loc_a, scale_a, df_b, loc_b, scale_b,
                                                                    tolerance):
    expected = _quad_shared_area(df_a, loc_a, scale_a, df_b, loc_b, scale_b)
    pair = [np.array([v], dtype=float) for v in (df_a, loc_a, scale_a, df_b, loc_b, scale_b)]
    assert shared_areas(*pair)[0] == pytest.approx(expected, abs=tolerance)
    assert shared_areas(*pair[3:], *pair[:3])[0] == pytest.approx(expected, abs=tolerance)  # either order


def test_student_t_cdf_is_within_1_1e_5_of_the_exact_one():
    t = np.concatenate([np.linspace(-12, 12, 2001), [-np.inf, np.inf]])
    for df in (2.0, 5.0, 29.0, 30.0, 130.0, 1000.0):
        cdf = student_t_cdf(np.broadcast_to(t[:, None], (t.size, 1)), np.array([df]))[:, 0]
        np.testing.assert_allclose(cdf, scipy.special.stdtr(df, t), rtol=0, atol=1.1e-5)


def test_identical_pdfs_have_proximity_one_and_disjoint_zero():
    df, loc, scale = (np.array([[1e6, 1e6, 1e6, 1e6]]), np.array([[0.0, 0.0, 50.0, 2.0]]),
                      np.array([[1.0, 1.0, 1.0, 1.0]]))
    s = similarity_matrix(df, loc, scale)[0]
    np.testing.assert_array_equal(s, s.T)
    np.testing.assert_allclose(np.diag(s), 1.0)
    assert s[0, 1] == pytest.approx(1.0, abs=1e-12)
    assert s[0, 2] == pytest.approx(0.0, abs=1e-12)
    # Two unit normals 2 apart share 2 Phi(-1) = 0.3173 of their area; either covers 2 - 0.3173.
    assert s[0, 3] == pytest.approx(0.31731 / (2 - 0.31731), abs=1e-5)


def test_wide_dataset_is_an_outlier():
    rng = np.random.default_rng(5)
    datasets = [rng.normal(0, 0.5, size=400) for _ in range(10)]
    datasets[6] = rng.normal(0, 3.0, size=400)
    mask = outlier_mask(datasets, min_fraction_of_median=0.5)
    assert mask.tolist() == [i == 6 for i in range(10)]


# --------------------------------------------------------------------------- Chauvenet
def test_chauvenet_limits_are_student_t_quantiles():
    post = GratingPosterior().updated(np.random.default_rng(6).normal(0.3, 0.6, size=50))
    df, loc, scale = 49.0, post.mu, post.predictive()[2]
    lower, upper = chauvenet_limits(post, 400)
    assert lower == pytest.approx(scipy.stats.t.ppf(0.25 / 400, df, loc, scale), rel=1e-12)
    assert upper == pytest.approx(scipy.stats.t.ppf(1 - 0.25 / 400, df, loc, scale), rel=1e-12)
    assert upper - loc == pytest.approx(loc - lower, rel=1e-12)


def test_anomalies_include_their_neighbourhood():
    y = np.zeros(20)
    y[[5, 15]] = [5.0, -5.0]
    y[10] = np.nan
    mask = anomaly_mask(y, -1.0, 1.0, neighbourhood=2)
    assert np.flatnonzero(mask).tolist() == [3, 4, 5, 6, 7, 13, 14, 15, 16, 17]


# --------------------------------------------------------------------------- confirmation
def test_three_gratings_at_one_time_confirm_a_hit_one_grating_does_not():
    masks = np.zeros((5, 100), dtype=bool)
    masks[0, 20:26] = masks[1, 21:27] = masks[2, 22:25] = True    # 3 gratings together
    masks[4, 70:75] = True                                       # a lone exceedance
    standardised = np.zeros((5, 100))
    standardised[1, 23] = 9.0
    hits = confirm_hits(masks, standardised, np.zeros(5, int), min_gratings=3, merge_gap=0)
    assert len(hits) == 1
    assert hits[0].gratings == (0, 1, 2)
    assert (hits[0].start, hits[0].stop, hits[0].sample) == (22, 25, 23)


def test_close_confirmed_stretches_merge_into_one_dataset():
    masks = np.zeros((3, 60), dtype=bool)
    masks[:, 10:13] = True
    masks[:, 16:19] = True
    hits_apart = confirm_hits(masks, np.zeros((3, 60)), np.zeros(3, int), min_gratings=3, merge_gap=2)
    hits_merged = confirm_hits(masks, np.zeros((3, 60)), np.zeros(3, int), min_gratings=3, merge_gap=4)
    assert len(hits_apart) == 2 and len(hits_merged) == 1
    assert (hits_merged[0].start, hits_merged[0].stop) == (10, 19)


def test_segments_at_different_offsets_meet_on_the_common_axis():
    masks = np.zeros((3, 10), dtype=bool)
    masks[0, 5:7] = True   # common times 5, 6
    masks[1, 2:4] = True   # offset 3: common times 5, 6
    masks[2, 0:2] = True   # offset 6: common times 6, 7
    hits = confirm_hits(masks, np.ones((3, 10)), np.array([0, 3, 6]), min_gratings=3, merge_gap=0)
    assert [(h.start, h.stop, h.gratings) for h in hits] == [(6, 7, (0, 1, 2))]


def test_hits_one_circumference_apart_are_one_defect():
    circumference = np.pi * 0.92
    rolled = np.array([0.10, 1.35, 0.10 + circumference + 0.04, 1.35 + circumference - 0.3])
    groups = group_by_revolution(rolled, circumference, tolerance_m=0.15)
    assert groups == [[0, 2], [1], [3]]


def test_unknown_diameter_groups_hits_any_allowed_circumference_apart():
    # A 0.84 m freight wheel judged without a header diameter: its hits 2.64 m apart are
    # one defect although a 0.92 m wheel's circumference (2.89 m) is beyond the tolerance.
    rolled = np.array([0.2, 0.2 + np.pi * 0.84, 1.4])
    assert group_by_revolution(rolled, np.pi * 0.92, tolerance_m=0.15) == [[0], [2], [1]]
    groups = group_by_revolution(rolled, (np.pi * 0.76, np.pi * 0.96), tolerance_m=0.15)
    assert groups == [[0, 1], [2]]


# --------------------------------------------------------------------------- discrimination, estimates
def test_weaker_coincident_hit_is_the_echo_of_the_stronger():
    from pipeline.flat.opposite import HitSummary, echo_source
    flat = HitSummary(wheel=(3, "right"), t_s=1.000, t_start_s=0.998, t_stop_s=1.004, peak_ue=60.0)
    mate = HitSummary(wheel=(3, "left"), t_s=1.001, t_start_s=0.999, t_stop_s=1.003, peak_ue=18.0)
    later = HitSummary(wheel=(4, "left"), t_s=1.100, t_start_s=1.098, t_stop_s=1.102, peak_ue=5.0)
    hits = [flat, mate, later]
    assert echo_source(mate, hits, coincidence_s=0.002, ratio=0.6) is flat
    assert echo_source(flat, hits, coincidence_s=0.002, ratio=0.6) is None
    assert echo_source(later, hits, coincidence_s=0.002, ratio=0.6) is None
    # similar strength on both wheels: both kept
    twin = HitSummary(wheel=(3, "left"), t_s=1.0, t_start_s=0.998, t_stop_s=1.004, peak_ue=50.0)
    assert echo_source(twin, [flat, twin], coincidence_s=0.002, ratio=0.6) is None


def test_chord_length_is_the_exact_chord():
    from pipeline.flat.estimates import chord_length_mm
    # R = 460 mm, d = 0.2 mm: L = 2 sqrt(2 R d - d^2) = 27.127 mm (simulator truth 27.129 mm)
    assert chord_length_mm(0.2, 0.92) == pytest.approx(2 * np.sqrt(2 * 460 * 0.2 - 0.04), rel=1e-12)
    assert chord_length_mm(460.0, 0.92) == pytest.approx(920.0)


def test_lost_samples_are_filled_like_np_interp():
    from pipeline.flat.wheel import _fill_lost
    rng = np.random.default_rng(8)
    x = rng.normal(size=(60, 4))
    x[rng.random(x.shape) < 0.3] = np.nan
    x[0, 1] = x[-1, 2] = np.nan  # lost at the ends: held at the nearest sample
    filled = _fill_lost(x)
    rows = np.arange(60)
    for j in range(4):
        ok = np.isfinite(x[:, j])
        np.testing.assert_allclose(filled[:, j], np.interp(rows, rows[ok], x[ok, j]), rtol=1e-12)


def test_fused_median_ignores_lost_samples_like_nanmedian():
    import warnings

    from pipeline.flat.nan_median import nan_median
    rng = np.random.default_rng(9)
    stack = rng.normal(size=(7, 30, 5))
    stack[rng.random(stack.shape) < 0.3] = np.nan
    stack[:, 0, 0] = np.nan
    for axis in range(3):  # the wheels of a fusion stack (0), a neighbour profile's gratings (2)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # nanmedian of the all-NaN column
            expected = np.nanmedian(stack, axis=axis)
        median, count = nan_median(stack, axis)
        np.testing.assert_allclose(median, expected, equal_nan=True)
        np.testing.assert_array_equal(count, np.isfinite(stack).sum(axis=axis))


def test_dilation_and_merging_equal_scipy_ndimage_morphology():
    rng = np.random.default_rng(0)
    for _ in range(300):
        n, r, gap = int(rng.integers(5, 120)), int(rng.integers(1, 6)), int(rng.integers(1, 8))
        y = rng.normal(size=(4, n))
        beyond = np.abs(y) > 1.5
        expected = scipy.ndimage.binary_dilation(beyond, structure=np.ones((1, 2 * r + 1), dtype=bool))
        assert np.array_equal(anomaly_mask(y, -1.5, 1.5, r), expected)
        confirmed = rng.random(n) < rng.uniform(0.05, 0.6)
        if not confirmed.any():
            continue
        closed = scipy.ndimage.binary_closing(np.pad(confirmed, gap), structure=np.ones(gap + 1, dtype=bool))
        labels, _ = scipy.ndimage.label(closed[gap:-gap])
        spans = [(s[0].start, s[0].stop) for s in scipy.ndimage.find_objects(labels)]
        hits = confirm_hits(np.tile(confirmed, (3, 1)), rng.normal(size=(3, n)), np.zeros(3, dtype=int), 3, gap)
        assert [(h.start, h.stop) for h in hits] == spans


# --------------------------------------------------------------------------- periodic background
def test_periodic_background_is_the_median_largest_anomaly_where_enough_gratings_see_the_wheel():
    # three gratings see the wheel in turn (segments offset by 300 samples): a sinusoid of
    # amplitude 1, 2 and 3 ue; from sample 600 to 999 all three see it, the third the largest
    phase = np.linspace(0, 100 * np.pi, 1000)
    rows = np.array([1.0, 2.0, 3.0])[:, None] * np.sin(phase)[None, :]
    offsets = np.array([0, 300, 600])
    expected = np.median(np.abs(rows[2, :400]))
    assert periodic_background_ue(rows, offsets, 3) == pytest.approx(expected)
    assert expected == pytest.approx(3 * np.sqrt(0.5), rel=0.02)  # median |sin| = 1/sqrt(2)
    # an isolated impact, 5 samples of 50 ue, does not move it
    struck = rows.copy()
    struck[:, 700:705] = 50.0
    assert periodic_background_ue(struck, offsets, 3) == pytest.approx(expected, rel=0.05)
    assert np.isnan(periodic_background_ue(rows, offsets, 4))


def test_periodic_backgrounds_of_stacked_wheels_equal_each_alone():
    rng = np.random.default_rng(12)
    wheels = []
    for n_gratings, n_samples in ((3, 200), (4, 150), (2, 120), (0, 150)):
        rows = rng.normal(size=(n_gratings, 200)) * rng.uniform(1, 4, size=(n_gratings, 1))
        rows[:, n_samples:] = np.nan  # this wheel's own samples end there: NaN padding
        rows[:, :rng.integers(0, 30)] = np.nan
        wheels.append((rows, rng.integers(0, 80, size=n_gratings)))
    together = periodic_backgrounds_ue(np.concatenate([rows for rows, _ in wheels]),
                                       np.concatenate([offsets for _, offsets in wheels]),
                                       [len(offsets) for _, offsets in wheels], 2)
    alone = [periodic_background_ue(rows, offsets, 2) for rows, offsets in wheels]
    assert np.isfinite(alone[:3]).all() and np.isnan(alone[3])
    np.testing.assert_array_equal(together, alone)


def test_periodic_background_refuses_offsets_that_do_not_match_the_rows():
    with pytest.raises(ValueError, match="offsets"):
        periodic_background_ue(np.zeros((3, 10)), np.array([0, 1]), 3)


def test_student_t_quantiles_of_repeated_pairs_equal_scipy_elementwise():
    df = np.array([[3.0, 40.0, 3.0], [40.0, 3.0, 1e5]])
    probability = np.array([[0.999, 0.999, 0.9], [0.999, 0.999, 0.75]])
    expected = np.array([[scipy.special.stdtrit(d, p) for d, p in zip(row_d, row_p)]
                         for row_d, row_p in zip(df, probability)])
    assert np.array_equal(student_t_quantiles(df, probability), expected)
    assert np.array_equal(student_t_quantiles(df, 0.999), scipy.special.stdtrit(df, 0.999))
    assert student_t_quantiles(np.zeros(0), 0.5).shape == (0,)
