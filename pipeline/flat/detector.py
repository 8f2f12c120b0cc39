"""The steps of wheel-flat detection (thesis ch. 5.1-5.2); :mod:`pipeline.flat.passage` runs them.

Steps:

1. per wheel: fit the crossing line, high-pass the foot strain with the repeated S-G filter
   (cut-off fixed along the rail), estimate the static load (:mod:`pipeline.flat.wheel`);
2. per rail: fuse the ideal round-wheel response and subtract it (:mod:`.normalise`);
3. per grating: drop outlier datasets by PDF overlap, update the site's NIG posterior
   (:mod:`.proximity`, :mod:`.posterior`);
4. per wheel and grating: Chauvenet limits from the posterior predictive, anomaly masks
   (:mod:`.chauvenet`); hits = at least 3 gratings together (:mod:`.confirmation`);
5. drop hits not under their own wheel, too weak, not above the wheel's periodic background
   (a polygon's force all along its path; :mod:`.background`), echoes of a stronger
   coincident hit on another wheel (the axle-mate, a bogie neighbour; :mod:`.opposite`), or
   ringing of another wheel's detected defect striking the rail outside the array whole
   revolutions away;
6. per wheel: group hits one revolution apart into defects, estimate size and force.

Steps 1 and 4 and the side-lobe check are per wheel; the echo and ringing checks of step 5
change only the ``targets`` they are given and read the other wheels as final context, so a
wheel can be decided early and stay decided.

Per-wheel and per-grating steps run on every wheel (grating) at hand in stacked passes
(:func:`~pipeline.flat.wheel.prepare_wheels`, :func:`~pipeline.flat.normalise.normalised_strains`,
:func:`judge_wheels`, :func:`~pipeline.flat.proximity.dataset_outliers`): each wheel gets the
same numbers, bit for bit, as alone; the batch only saves the per-call cost.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from schemas.layout import Layout
from schemas.messages import FlatDefect, FlatResult, SensorHealth

from pipeline.flat.background import periodic_backgrounds_ue
from pipeline.flat.chauvenet import anomaly_mask, chauvenet_half_widths
from pipeline.flat.confirmation import Hit, confirm_hits, group_by_revolution
from pipeline.flat.estimates import (flat_length_mm, flat_size, hit_impact_frequencies_hz, impact_amplitude_ue,
                                     impact_kN, sleeper_cosine_at)
from pipeline.flat.opposite import HitSummary, echo_source
from pipeline.flat.params import FlatParams
from pipeline.flat.posterior import GratingPosterior, column_moments, predictives, row_moments
from pipeline.flat.proximity import dataset_outliers
from pipeline.flat.stacking import ELEMENTWISE_SAMPLES, cache_sized_chunks
from pipeline.flat.state import FlatSiteState
from pipeline.flat.wheel import PreparedWheel

WheelKey = tuple[int, str]
_MIN_DATASET_SAMPLES = 3
_STACKED_SAMPLES = 300_000
"""Samples :func:`judge_wheels` stacks in one pass (~2.4 MB per float64 array): with the strain
minus the location formed only for wheels with a hit, fewer, larger stacks measured faster than
100k (judge_wheels -10 % at 10-120 km/h); 600k and more slower again."""


@dataclass(frozen=True)
class FlatWheelResult:
    """Flat verdict and load figures of one wheel.

    Attributes
    ----------
    flat : FlatResult
    static_load_kN : float or None
        Quasi-static wheel load from the crossing strain over the influence peak.
    peak_dynamic_load_kN : float or None
        Largest wheel load seen: the largest crossing load, or a hit's impact force.
    dynamic_ratio : float or None
        peak_dynamic_load_kN / static_load_kN.
    evidence : dict
        JSON-able audit record: timing, filter, limits, hits and their amplitudes.
    """

    flat: FlatResult
    static_load_kN: float | None
    peak_dynamic_load_kN: float | None
    dynamic_ratio: float | None
    evidence: dict = field(default_factory=dict)


@dataclass
class Judged:
    """Per-wheel intermediate results between steps 4 and 6.

    ``limits`` maps a used grating to its Chauvenet limits [lower, upper] (microstrain; not
    modified once judged, the evidence shares them); ``rejected`` maps a confirmed hit's
    index to why it is not this wheel's defect;
    ``background_ue`` is the wheel's periodic background (:mod:`.background`, microstrain),
    NaN when no hit came as far as being compared with it.  ``moments`` holds the
    :func:`~pipeline.flat.posterior.column_moments` of the normalised strain it was judged on,
    one per grating of the wheel, when every grating was stacked for judging (else None), so
    the posterior update need not read the samples again.
    """

    wheel: PreparedWheel
    gratings_used: list[str]
    hits: list[Hit]
    summaries: list[HitSummary]
    peaks_by_grating: list[dict[str, float]]
    limits: dict[str, list[float]]
    rejected: dict[int, str] = field(default_factory=dict)
    background_ue: float = float("nan")
    moments: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None


def unusable_gratings(layout: Layout, sensor_health: list[SensorHealth]) -> dict[str, str]:
    """Gratings known unusable before looking (layout ``faulty``, segmenter health), with the reason."""
    unusable = {s.id: "marked faulty in the layout" for s in layout.sensors if s.faulty}
    for health in sensor_health:
        if health.status != "ok":
            unusable.setdefault(health.sensor_id, f"passage health: {health.status}")
    return unusable


@dataclass(frozen=True)
class GratingDatasets:
    """Sufficient statistics of every (grating, wheel) dataset's finite normalised samples, grating by grating.

    Attributes
    ----------
    grating_ids : list of str
        Gratings with at least one dataset, sorted, length n_gr.
    sets_per_grating : ndarray of int, shape (n_gr,)
    counts : ndarray of int, shape (n_sets,)
        Samples of each dataset (>= 3): grating by grating, each grating's wheels in sorted order.
    sums : ndarray, shape (n_sets,)
        Their sums (microstrain).
    squares : ndarray, shape (n_sets,)
        Sums of their squared deviations from their mean (microstrain^2).
    """

    grating_ids: list[str]
    sets_per_grating: np.ndarray
    counts: np.ndarray
    sums: np.ndarray
    squares: np.ndarray


def datasets_by_grating(normalised: dict[WheelKey, np.ndarray], wheels: dict[WheelKey, PreparedWheel],
                        known: dict[WheelKey, tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None
                        ) -> GratingDatasets:
    """Every (grating, wheel) with at least 3 finite normalised samples, wheels in sorted order.

    ``known`` may give wheels' :func:`~pipeline.flat.posterior.column_moments` of ``normalised``
    already computed (:attr:`Judged.moments`); the others are computed here.
    """
    keys = sorted(wheels)
    known = known or {}
    missing = [key for key in keys if key not in known]
    computed = column_moments([normalised[key] for key in missing])
    ends = np.cumsum([normalised[key].shape[1] for key in missing]).tolist()
    spans = dict(zip(missing, zip([0] + ends[:-1], ends)))
    parts = [known[key] if key in known else tuple(m[spans[key][0]:spans[key][1]] for m in computed)
             for key in keys]
    if not parts:
        return GratingDatasets([], np.zeros(0, dtype=int), np.zeros(0, dtype=int), np.zeros(0), np.zeros(0))
    counts, sums, squares = (np.concatenate([part[m] for part in parts]) for m in range(3))
    ids = [g for key in keys for g in wheels[key].grating_ids]
    kept = np.flatnonzero(counts >= _MIN_DATASET_SAMPLES)
    grating_ids = sorted({ids[i] for i in kept.tolist()})
    rank_of = {g: r for r, g in enumerate(grating_ids)}
    ranks = np.array([rank_of[ids[i]] for i in kept.tolist()], dtype=int)
    chosen = kept[np.argsort(ranks, kind="stable")]  # grating by grating, wheels still in sorted order
    return GratingDatasets(grating_ids, np.bincount(ranks, minlength=len(grating_ids)), counts[chosen],
                           sums[chosen], squares[chosen])


def update_posteriors(datasets: GratingDatasets, state: FlatSiteState,
                      params: FlatParams) -> tuple[dict[str, GratingPosterior], dict[str, int]]:
    """Each grating's posterior after the passage's inlier datasets, and its outlier count.

    One update with all of a grating's inliers pooled equals updating wheel by wheel
    (conjugacy); the pooled sum of squared deviations is each dataset's own plus
    n_i (ybar_i - ybar)^2.
    """
    posteriors = dict(state.posteriors)
    if not datasets.grating_ids:
        return posteriors, {}
    is_outlier = dataset_outliers(datasets.counts, datasets.sums, datasets.squares, datasets.sets_per_grating,
                                  params.outlier_proximity_fraction)
    first = np.cumsum(datasets.sets_per_grating) - datasets.sets_per_grating
    counts = np.where(is_outlier, 0, datasets.counts)
    n = np.add.reduceat(counts, first)
    with np.errstate(invalid="ignore", divide="ignore"):  # a grating with no inlier: NaN, not used
        mean = np.add.reduceat(np.where(is_outlier, 0.0, datasets.sums), first) / n
        between = counts * np.square(datasets.sums / datasets.counts
                                     - np.repeat(mean, datasets.sets_per_grating))
    squares = np.add.reduceat(np.where(is_outlier, 0.0, datasets.squares + between), first)
    outliers = {}
    for gid, inliers, ybar, ss, n_out in zip(datasets.grating_ids, n.tolist(), mean.tolist(), squares.tolist(),
                                             np.add.reduceat(is_outlier, first).tolist()):
        prior = posteriors.get(gid, GratingPosterior()).tempered(params.prior_max_samples)
        posteriors[gid] = prior.updated_by_moments(float(inliers), ybar, ss) if inliers else prior
        outliers[gid] = int(n_out)
    return posteriors, outliers


def judge_wheel(wheel: PreparedWheel, y: np.ndarray, posteriors: dict[str, GratingPosterior],
                params: FlatParams) -> Judged:
    """Chauvenet anomalies, confirmed hits and the per-wheel plausibility checks."""
    return judge_wheels([wheel], [y], posteriors, params)[0]


def judge_wheels(wheels: list[PreparedWheel], ys: list[np.ndarray], posteriors: dict[str, GratingPosterior],
                 params: FlatParams) -> list[Judged]:
    """:func:`judge_wheel` of several wheels, their gratings judged in stacked passes.

    The informative gratings of all wheels are the rows of NaN-padded arrays of cache size
    (a padded sample is never anomalous and dilates nothing into the wheel's own samples),
    limits come from one predictive pass, and hits are confirmed in one call on a time axis
    where the wheels lie apart by more than the merge gap, so no hit can join two wheels;
    every (hit, grating) pair is measured in one pass over the samples of its span.  Each
    wheel gets the same result as alone, bit for bit.

    Parameters
    ----------
    wheels : list of PreparedWheel
    ys : list of ndarray, shape (n_seg, n_g) each
        Their normalised strain.
    posteriors : dict of str to GratingPosterior
    params : FlatParams

    Returns
    -------
    list of Judged, in the order of ``wheels``.
    """
    judged: list[Judged | None] = [None] * len(wheels)
    informative = {g for g, p in posteriors.items() if p.is_informative}
    columns_of: dict[tuple[str, ...], list[int]] = {}  # the informative columns; a rail's wheels mostly share them
    candidates = []  # (index, informative columns)
    for i, wheel in enumerate(wheels):
        if wheel.grating_ids not in columns_of:
            columns_of[wheel.grating_ids] = [j for j, gid in enumerate(wheel.grating_ids) if gid in informative]
        columns = columns_of[wheel.grating_ids]
        if len(columns) < params.min_gratings:
            counts = np.isfinite(ys[i][:, columns]).sum(axis=0).tolist()
            judged[i] = Judged(wheel, [wheel.grating_ids[j] for j, count in zip(columns, counts)
                                       if count >= _MIN_DATASET_SAMPLES], [], [], [], {})
        else:
            candidates.append((i, columns))
    if not candidates:
        return judged
    # Each grating's predictive once.
    ids = sorted({wheels[i].grating_ids[j] for i, columns in candidates for j in columns})
    predictive = ({g: r for r, g in enumerate(ids)}, np.stack(predictives([posteriors[g] for g in ids])))
    for chunk in cache_sized_chunks(candidates, [len(columns) * ys[i].shape[0] for i, columns in candidates],
                                    _STACKED_SAMPLES):
        for i, result in _judge_stack(chunk, wheels, ys, predictive, params):
            judged[i] = result
    return judged


def _judge_stack(chunk: list[tuple[int, list[int]]], wheels: list[PreparedWheel], ys: list[np.ndarray],
                 predictive: tuple[dict[str, int], np.ndarray], params: FlatParams) -> list[tuple[int, Judged]]:
    """Judge the wheels of one chunk of :func:`judge_wheels` (see there).

    ``chunk`` holds each wheel's index and its informative columns; ``predictive`` gives each
    grating's column of an array of the posterior predictives' (df, loc, scale), shape (3, n).
    Returns (index, Judged) pairs.
    """
    widths = [len(columns) for _, columns in chunk]
    first = np.cumsum([0] + widths).tolist()
    series = np.full((first[-1], max(ys[i].shape[0] for i, _ in chunk)), np.nan)  # (informative gratings, samples)
    for (i, columns), r0, r1 in zip(chunk, first[:-1], first[1:]):
        series[r0:r1, :ys[i].shape[0]] = ys[i].T if len(columns) == ys[i].shape[1] else ys[i].T[columns]
    counts, sums, squares = _stack_moments(series, [ys[i].shape[0] for i, _ in chunk], first)
    # A wheel judged on every grating keeps its moments for the posterior update.
    moments = {i: (counts[r0:r1], sums[r0:r1], squares[r0:r1])
               for (i, columns), r0, r1 in zip(chunk, first[:-1], first[1:]) if len(columns) == ys[i].shape[1]}
    results = []
    if not np.all(counts >= _MIN_DATASET_SAMPLES):  # a grating that lost its samples is not used
        enough = (counts >= _MIN_DATASET_SAMPLES).tolist()
        kept_rows, kept = [], []
        for (i, columns), r0, r1 in zip(chunk, first[:-1], first[1:]):
            rows = [r for r in range(r0, r1) if enough[r]]
            used = [columns[r - r0] for r in rows]
            if len(used) < params.min_gratings:
                results.append((i, Judged(wheels[i], [wheels[i].grating_ids[j] for j in used], [], [], [], {},
                                          moments=moments.get(i))))
            else:
                kept_rows += rows
                kept.append((i, used))
        if not kept:
            return results
        chunk, series, counts = kept, series[kept_rows], counts[kept_rows]
        widths = [len(columns) for _, columns in chunk]
        first = np.cumsum([0] + widths).tolist()
    used_ids = [[wheels[i].grating_ids[j] for j in columns] for i, columns in chunk]
    column_of, table = predictive
    df, loc, scales = table[:, [column_of[g] for used in used_ids for g in used]]
    half_widths = chauvenet_half_widths(df, scales, counts)
    for (i, _), judged in zip(chunk, _judged_rows(chunk, used_ids, wheels, ys, series, loc, scales, half_widths,
                                                  first, params)):
        judged.moments = moments.get(i)
        results.append((i, judged))
    return results


def _stack_moments(series: np.ndarray, n_seg: list[int], first: list[int]
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`~pipeline.flat.posterior.row_moments` of a judged stack, each wheel's rows over its own n_seg samples.

    So a wheel's numbers are those it gets alone (a sum over padding would group its samples
    differently).  ``first`` gives each wheel's first row (and the end).
    """
    if len(set(n_seg)) == 1:  # usually: no padding
        return row_moments(series[:, :n_seg[0]])
    counts, sums, squares = np.zeros(series.shape[0], dtype=int), np.zeros(series.shape[0]), np.zeros(series.shape[0])
    for length in set(n_seg):
        rows = np.concatenate([np.arange(r0, r1) for n, r0, r1 in zip(n_seg, first[:-1], first[1:]) if n == length])
        counts[rows], sums[rows], squares[rows] = row_moments(series[rows, :length])
    return counts, sums, squares


def _judged_rows(chunk: list[tuple[int, list[int]]], used_ids: list[list[str]], wheels: list[PreparedWheel],
                 ys: list[np.ndarray], series: np.ndarray, loc: np.ndarray, scales: np.ndarray,
                 half_widths: np.ndarray, first: list[int], params: FlatParams) -> list[Judged]:
    """Hits and checks of a chunk's wheels whose used gratings are the rows of ``series``.

    ``series`` (n_rows, n_samples) holds each wheel's used gratings' normalised strain, NaN
    padded, wheel k in rows ``first[k]:first[k + 1]``; ``loc``, ``scales`` and
    ``half_widths`` (microstrain, shape (n_rows,)) are each row's predictive location and
    scale and its Chauvenet half-width.  The strain minus the location is formed only for
    the rows of wheels with a confirmed hit.
    """
    sizes = [len(columns) for _, columns in chunk]
    lower, upper = loc - half_widths, loc + half_widths
    masks = np.empty(series.shape, dtype=bool)
    # Gratings' segments start at different window samples: each wheel's hits are confirmed on
    # one time axis whose sample 0 is its earliest segment start.
    starts = np.concatenate([wheels[i].segment_start if len(columns) == wheels[i].segment_start.size
                             else wheels[i].segment_start[columns] for i, columns in chunk])
    earliest = np.minimum.reduceat(starts, first[:-1])
    all_offsets = starts - np.repeat(earliest, sizes)
    latest = np.maximum.reduceat(all_offsets, first[:-1]).tolist()
    origins = earliest.tolist()
    offsets = [all_offsets[r0:r1] for r0, r1 in zip(first[:-1], first[1:])]
    groups = {}
    for k, (i, _) in enumerate(chunk):
        wheel = wheels[i]
        neighbourhood = int(round(params.anomaly_neighbourhood_s * wheel.rate_hz))
        merge_gap = int(round(max(params.hit_merge_min_s, params.hit_merge_m / wheel.speed_mps)
                              * wheel.rate_hz))
        groups.setdefault((neighbourhood, merge_gap), []).append(k)
    hits: list[list[Hit]] = [[] for _ in chunk]
    for (neighbourhood, merge_gap), members in groups.items():
        # Usually one group: every row, no copies.
        rows = (np.concatenate([np.arange(first[k], first[k + 1]) for k in members]) if len(groups) > 1
                else slice(None))
        masks[rows] = anomaly_mask(series[rows], lower[rows, None], upper[rows, None], neighbourhood)
        # Each wheel's time axis placed after the previous one's end plus more than the merge gap.
        local = [offsets[k] for k in members]
        extents = [latest[k] + series.shape[1] + merge_gap + 1 for k in members]
        bases = np.concatenate([[0], np.cumsum(extents)[:-1]]).astype(int)
        row_bases = np.concatenate([[0], np.cumsum([sizes[k] for k in members])[:-1]]).astype(int)
        found = confirm_hits(masks[rows], series[rows], np.concatenate(
            [base + offsets for base, offsets in zip(bases, local)]), params.min_gratings, merge_gap,
            loc[rows], scales[rows])
        for hit in found:
            m = int(np.searchsorted(bases, hit.start, side="right")) - 1
            base = int(bases[m])
            hits[members[m]].append(Hit(sample=hit.sample - base, start=hit.start - base, stop=hit.stop - base,
                                        gratings=tuple(g - int(row_bases[m]) for g in hit.gratings)))
    # Every (hit, grating) pair of the chunk measured in one pass.
    pair_rows, pair_offsets, pair_hits = [], [], []
    for k, (i, _) in enumerate(chunk):
        if not hits[k]:
            continue
        local = offsets[k].tolist()
        half = _impact_half_samples(wheels[i], params)
        for hit in hits[k]:
            pair_rows += [first[k] + g for g in hit.gratings]
            pair_offsets += [local[g] for g in hit.gratings]
            pair_hits += [[hit.start, hit.stop, hit.sample, half]] * len(hit.gratings)
    if pair_rows:
        largest, impact_rms = _hit_grating_peaks(series, loc, np.array(pair_rows), np.array(pair_offsets),
                                                 np.array(pair_hits))
        largest, impact_rms = largest.tolist(), impact_rms.tolist()
    measured: list[list[tuple[list[float], list[float]]]] = []  # per wheel, per hit
    at = 0  # first pair of the wheel's first hit
    for k in range(len(chunk)):
        measured.append([])
        for hit in hits[k]:
            measured[k].append((largest[at:at + len(hit.gratings)], impact_rms[at:at + len(hit.gratings)]))
            at += len(hit.gratings)
    spreads = _neighbour_fractions(chunk, used_ids, wheels, hits, measured, series, loc, offsets, first, params)
    # The periodic background of the wheels with a hit, a cache-sized stack of them at a time
    # (a hit may not need it).
    hit_wheels = [k for k in range(len(chunk)) if hits[k]]
    backgrounds = {}
    for group in cache_sized_chunks(hit_wheels, [sizes[k] * series.shape[1] for k in hit_wheels], ELEMENTWISE_SAMPLES):
        rows = np.concatenate([np.arange(first[k], first[k + 1]) for k in group])
        backgrounds.update(zip(group, periodic_backgrounds_ue(series[rows] - loc[rows, None], all_offsets[rows],
                                                              [sizes[k] for k in group], params.min_gratings)))
    results = []
    bounds = np.stack([lower, upper], axis=1).tolist()  # [lower, upper] per row, as the evidence lists them
    for k, ((i, columns), used) in enumerate(zip(chunk, used_ids)):
        r0, r1 = first[k], first[k + 1]
        limits = dict(zip(used, bounds[r0:r1]))
        results.append(_checked_hits(wheels[i], used, columns, hits[k], measured[k], spreads[k], backgrounds[k],
                                     origins[k], half_widths[r0:r1], limits, params) if hits[k]
                       else Judged(wheels[i], used, [], [], [], limits))  # most wheels
    return results


def _impact_half_samples(wheel: PreparedWheel, params: FlatParams) -> int:
    """Half-width (samples) of a hit's impact: half of hit_merge_m of rolling."""
    return max(int(round(0.5 * params.hit_merge_m / wheel.speed_mps * wheel.rate_hz)), 1)


def _hit_grating_peaks(series: np.ndarray, loc: np.ndarray, rows: np.ndarray, offsets: np.ndarray,
                       hits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Largest |strain - loc| over each (hit, grating) pair's anomaly and the RMS over its impact.

    Parameters
    ----------
    series : ndarray, shape (n_rows, n_samples)
        Normalised strain (microstrain); NaN where not observed.
    loc : ndarray, shape (n_rows,)
        Each row's predictive location (microstrain).
    rows, offsets : ndarray of int, shape (n_pairs,)
        Each pair's row of ``series`` and that row's start on the hit's time axis.
    hits : ndarray of int, shape (n_pairs, 4)
        The pair's hit on that axis: start, stop, excitation sample, impact half-width.

    Returns
    -------
    largest, impact_rms : ndarray, shape (n_pairs,)
        Microstrain; NaN where the span (impact) holds no finite sample.
    """
    n_samples = series.shape[1]
    start, stop, at, half = hits.T
    lo, hi = (np.clip(edge - offsets, 0, n_samples) for edge in (start, stop))  # on the row's own samples
    # Only the samples of each pair's span, one after another (a hit spans a small part of a row).
    lengths = np.maximum(hi - lo, 0)
    spanned = np.flatnonzero(lengths)
    first = np.cumsum(lengths) - lengths
    within = np.arange(int(lengths.sum())) - np.repeat(first, lengths)  # sample index within the span
    magnitude = np.abs(np.ravel(series)[np.repeat(rows * n_samples + lo, lengths) + within]
                       - np.repeat(loc[rows], lengths))
    impact_start = np.maximum(at - offsets - half, lo) - lo
    impact_stop = np.minimum(at - offsets + half + 1, hi) - lo
    in_impact = ((within >= np.repeat(impact_start, lengths)) & (within < np.repeat(impact_stop, lengths))
                 & np.isfinite(magnitude))
    largest, impact_rms = np.full(rows.size, np.nan), np.full(rows.size, np.nan)
    if spanned.size:
        largest[spanned] = np.fmax.reduceat(magnitude, first[spanned])
        counts = np.add.reduceat(in_impact, first[spanned])
        with np.errstate(invalid="ignore"):
            impact_rms[spanned] = np.sqrt(np.add.reduceat(np.where(in_impact, magnitude, 0.0) ** 2, first[spanned])
                                          / counts)
    return largest, impact_rms


def _strongest(gratings: tuple[int, ...], largest: list[float]) -> int | None:
    """Index in ``gratings`` of the grating with the largest finite peak (the first of equals), or None."""
    finite = [(v, -n) for n, v in enumerate(largest) if v == v]
    return -max(finite)[1] if finite else None


def _neighbour_fractions(chunk: list[tuple[int, list[int]]], used_ids: list[list[str]], wheels: list[PreparedWheel],
                         hits: list[list[Hit]], measured: list[list[tuple[list[float], list[float]]]],
                         series: np.ndarray, loc: np.ndarray, offsets: list[np.ndarray], first: list[int],
                         params: FlatParams) -> list[list[tuple[tuple[str, str], float] | None]]:
    """Per wheel and hit: the strongest grating's two adjacent gratings and the larger one's share of its impact RMS.

    The share is the larger of the two adjacent gratings' RMS over the hit's impact divided
    by the strongest grating's (the RMS over the impact itself, not the largest sample over
    the whole anomaly: a neighbour's largest can come from noise or ringing elsewhere in a
    long low-speed anomaly).  None unless both gratings one pitch either side are used and
    observed over the hit (an end grating, a dead or lost neighbour: the nearer side of the
    impact is unknown, so nothing is judged), or when the strongest grating has no impact RMS.
    Every pair of the chunk is measured in one pass (a row's padding is NaN: no sample).

    Parameters
    ----------
    chunk, used_ids, wheels, hits : as in :func:`_judged_rows`
    measured : list of list of (list of float, list of float)
        Per wheel and hit, its gratings' largest |strain| and impact RMS (NaN where none).
    series, loc : ndarray, shape (n_rows, n_samples) and (n_rows,)
        The chunk's used gratings' normalised strain and predictive location, one row per
        (wheel, grating).
    offsets : list of ndarray of int
        Per wheel, its used gratings' segment starts on its hits' time axis.
    first : list of int
        Per wheel, its first row of ``series`` (and the end).
    params : FlatParams
    """
    spreads: list[list] = [[None] * len(h) for h in hits]
    pending: list[tuple[int, int, list[int], float]] = []  # (wheel, hit, adjacent, rms)
    rows, row_starts, spans = [], [], []  # of the adjacent gratings: their rows, starts and hit spans
    adjacencies: dict[tuple, list[list[bool]]] = {}  # by (grating ids, used columns)
    for k, (i, columns) in enumerate(chunk):
        if not hits[k]:
            continue
        wheel = wheels[i]
        layout_key = (wheel.grating_ids, tuple(columns))  # wheels of a rail mostly share their gratings
        if layout_key not in adjacencies:
            positions = wheel.grating_x_m[columns]  # m, of the used gratings
            pitch = float(np.diff(np.sort(wheel.grating_x_m)).min())
            # np.isclose(|x_a - x_b|, pitch, rtol=0.25) of every pair, without its per-call cost.
            adjacencies[layout_key] = (np.abs(np.abs(positions[None, :] - positions[:, None]) - pitch)
                                       <= 1e-8 + 0.25 * pitch).tolist()
        adjacency = adjacencies[layout_key]
        half = _impact_half_samples(wheel, params)
        starts = offsets[k].tolist()
        for h, (hit, (largest, impact_rms)) in enumerate(zip(hits[k], measured[k])):
            n = _strongest(hit.gratings, largest)
            if n is None or impact_rms[n] != impact_rms[n]:
                continue
            adjacent = [j for j, near in enumerate(adjacency[hit.gratings[n]]) if near]
            if len(adjacent) != 2:
                continue
            pending.append((k, h, adjacent, impact_rms[n]))
            rows += [first[k] + j for j in adjacent]
            row_starts += [starts[j] for j in adjacent]
            spans += [[hit.start, hit.stop, hit.sample, half]] * 2
    if rows:
        _, neighbour_rms = _hit_grating_peaks(series, loc, np.array(rows), np.array(row_starts), np.array(spans))
        for (k, h, adjacent, strongest_rms), pair in zip(pending, neighbour_rms.reshape(-1, 2).tolist()):
            if math.isfinite(pair[0]) and math.isfinite(pair[1]):
                used = used_ids[k]
                spreads[k][h] = (used[adjacent[0]], used[adjacent[1]]), max(pair) / strongest_rms
    return spreads


def _checked_hits(wheel: PreparedWheel, used: list[str], columns: list[int], hits: list[Hit],
                  measured: list[tuple[list[float], list[float]]],
                  spreads: list[tuple[tuple[str, str], float] | None], periodic_background: float, origin: int,
                  half_widths: np.ndarray, limits: dict[str, list[float]], params: FlatParams) -> Judged:
    """One wheel's confirmed hits with their peaks and the per-wheel plausibility checks.

    ``measured`` holds per hit its gratings' largest |strain| and impact RMS
    (:func:`_hit_grating_peaks`, NaN where none), ``spreads`` per hit its strongest grating's
    neighbours' share of its impact RMS (:func:`_neighbour_fractions`), ``periodic_background``
    the wheel's (:func:`~pipeline.flat.background.periodic_background_ue`, microstrain), kept in
    the result only when a hit came as far as being compared with it.  The hits' time axis
    starts at window sample ``origin``.
    """
    background = None  # set at the first hit compared with it: most wheels have none
    summaries, peaks, rejected = [], [], {}
    for i, (hit, (largest, impact_rms), spread) in enumerate(zip(hits, measured, spreads)):
        per_grating = {used[g]: v for g, v in zip(hit.gratings, largest) if v == v}
        rms = {g: v for g, v in zip(hit.gratings, impact_rms) if v == v}
        t_hit = wheel.time_s(origin + hit.sample)
        summaries.append(HitSummary(wheel=wheel.key, t_s=t_hit, t_start_s=wheel.time_s(origin + hit.start),
                                    t_stop_s=wheel.time_s(origin + hit.stop - 1),
                                    peak_ue=max(per_grating.values(), default=0.0)))
        peaks.append(per_grating)
        if not per_grating or not rms:
            rejected[i] = "no finite samples"
            continue
        strongest = max(per_grating, key=per_grating.get)
        g = used.index(strongest)
        # The hit is placed by the RMS over the impact itself (hit_merge_m of rolling around
        # the excitation time), not by the largest sample of the whole anomaly: above
        # ~100 km/h an impact rings the rail at 1-2.5 kHz, barely damped over the array, and
        # which grating's 5 kHz samples catch a crest of that ringing is chance (a grating
        # 0.42 m away peaked 14 % above the one under the impact).  Gratings either side of
        # the impact can be within a few per cent of each other; the nearer of those places it.
        loudest = max(rms.values())
        near = [n for n, v in rms.items() if v >= params.location_peak_fraction * loudest]
        offset = min(abs(wheel.grating_x_m[columns[n]] - wheel.position_m(t_hit)) for n in near)
        if offset > params.hit_location_tolerance_m:
            rejected[i] = (f"gratings within {params.location_peak_fraction:.0%} of the hit's largest RMS "
                           f"({used[max(rms, key=rms.get)]}) are >= {offset:.2f} m from the wheel")
        elif per_grating[strongest] < params.min_peak_over_limit * half_widths[g]:
            rejected[i] = (f"peak {per_grating[strongest]:.2f} ue is below {params.min_peak_over_limit} "
                           f"x the {strongest} limit")
        elif spread is not None and spread[1] < params.min_neighbour_fraction:
            rejected[i] = (f"the gratings adjacent to {strongest} ({', '.join(spread[0])}) carry at most "
                           f"{spread[1]:.2f} of its impact RMS {rms[g]:.2f} ue, below "
                           f"min_neighbour_fraction {params.min_neighbour_fraction}: one grating disturbed, "
                           "not an impact on the rail")
        else:
            background = periodic_background
            if per_grating[strongest] < params.min_peak_over_background * background:
                rejected[i] = (f"peak {per_grating[strongest]:.2f} ue is below {params.min_peak_over_background} "
                               f"x the wheel's periodic background ({background:.2f} ue): out-of-roundness "
                               "acting all along its path, not an impact")
    return Judged(wheel, used, hits, summaries, peaks, limits, rejected,
                  float("nan") if background is None else background)


def mark_side_lobes(j: Judged, params: FlatParams) -> None:
    """Reject hits that sit just before or after a clearly stronger hit of the same wheel.

    The stronger hit may itself be rejected (e.g. a neighbour's impact): its lobes are still
    not a defect of this wheel.
    """
    reach_s = max(params.side_lobe_m / j.wheel.speed_mps, params.side_lobe_min_s)
    for i, hit in enumerate(j.summaries):
        if i in j.rejected:
            continue
        for k, other in enumerate(j.summaries):
            if (k != i
                    and abs(other.t_s - hit.t_s) <= reach_s
                    and hit.peak_ue < params.side_lobe_ratio * other.peak_ue):
                j.rejected[i] = f"side lobe of the hit at {other.t_s:.4f} s"
                break


def wheel_spacing_m(timing: dict[WheelKey, tuple[float, float]], target: WheelKey, other: WheelKey) -> float:
    """Distance (m) along the rail between two wheels: the target's speed times their middle-time gap.

    ``timing`` maps a wheel to its axle's (array-middle time s, speed m/s), the same figures
    :class:`pipeline.flat.passage.FlatPassage` takes an axle's context with, so a wheel
    farther than a reach from the target is outside any context that long.
    """
    t_target, speed_mps = timing[target]
    return speed_mps * abs(timing[other][0] - t_target)


def mark_echoes(judged: dict[WheelKey, Judged], timing: dict[WheelKey, tuple[float, float]],
                params: FlatParams, targets: set[WheelKey]) -> None:
    """Reject hits of the ``targets`` wheels that are a weaker copy of a coincident hit on another wheel.

    The other wheels of ``judged`` are context whose decisions are final (not changed); only
    those within ``params.echo_reach_m`` of the target (:func:`wheel_spacing_m`) count.

    The axle-mate's hits count even when they are not its own defect (e.g. placed away from
    it): the wheelset still carried that impact to this rail.
    """
    for key in sorted(targets):
        j = judged[key]
        if len(j.rejected) == len(j.summaries):  # nothing left to reject (most wheels)
            continue
        near = [o for k, o in judged.items() if wheel_spacing_m(timing, key, k) <= params.echo_reach_m]
        kept = [(o.wheel.rail, o.summaries[i]) for o in near for i in range(len(o.hits)) if i not in o.rejected]
        coincidence_s = params.opposite_coincidence_m / j.wheel.speed_mps
        same_rail = [h for rail, h in kept if rail == j.wheel.rail]
        mate = [h for o in near if o.wheel.rail != j.wheel.rail and o.wheel.key[0] == key[0] for h in o.summaries]
        # Another axle's impact reaches this rail only as its mate's echo ringing along the rail.
        other_axles = [h for rail, h in kept if rail != j.wheel.rail and h.wheel[0] != key[0]]
        for i, hit in enumerate(j.summaries):
            if i in j.rejected:
                continue
            source = (echo_source(hit, same_rail, coincidence_s, params.ringing_ratio)
                      or echo_source(hit, mate, coincidence_s, params.opposite_ratio)
                      or echo_source(hit, other_axles, coincidence_s, params.cross_ringing_ratio))
            if source is not None:
                j.rejected[i] = (f"echo of the impact on axle {source.wheel[0]} {source.wheel[1]} "
                                 f"({source.peak_ue:.1f} ue)")


def _rolled_m(j: Judged, i: int) -> float:
    """Distance (m) the wheel has rolled since the array middle at hit ``i``."""
    return j.wheel.speed_mps * (j.summaries[i].t_s - j.wheel.t_mid_s)


def ringing_turns(shortest_m: float, half_array_m: float, params: FlatParams) -> int:
    """Most whole revolutions between a defect's observed hit and a strike whose ringing can pass for a hit.

    The observed hit is within ``half_array + own_zone`` of the array middle, so is the
    wheel seeing the strike n revolutions later, and the strike is at most
    ``ringing_reach_m`` from that wheel: n C - tolerance <= reach + 2 (half_array + own_zone),
    C the shortest circumference (m).  2 with the 3 m array at reaches of 1.2-4.6 m.
    """
    visible_m = 2.0 * (half_array_m + params.own_zone_m)
    return int((params.ringing_reach_m + visible_m + params.revolution_tolerance_m) // shortest_m)


def mark_ringing(judged: dict[WheelKey, Judged], circumferences: dict[WheelKey, tuple[float, float]],
                 timing: dict[WheelKey, tuple[float, float]], half_array_m: float,
                 params: FlatParams, targets: set[WheelKey]) -> None:
    """Reject hits of the ``targets`` wheels that coincide with another wheel's defect striking outside the array.

    A defect seen once under the array strikes the rail again every circumference; those
    strikes fall outside the gratings' reach of their own wheel, but their ringing reaches
    the gratings under wheels within ``params.ringing_reach_m`` (:func:`wheel_spacing_m`),
    over as many revolutions as :func:`ringing_turns` allows.  Without a known diameter the
    strike can be anywhere in the span the possible circumferences allow (0.17 s wide two
    revolutions out at 20 km/h), so the whole span is taken.  A strike reaches the other
    rail only through its axle-mate (a fraction of the force, ``cross_ringing_ratio``), so a
    hit there is the strike's ringing only when weaker than that fraction of the defect's.
    """
    # Strongest defects first: a hit that is itself ringing strikes nothing.
    defects = []  # (peak ue, source wheel, hit index of its strongest hit, strike spans (s, s))
    for key, j in judged.items():
        kept = [i for i in range(len(j.hits)) if i not in j.rejected]
        if not kept:  # most wheels
            continue
        shortest, longest = circumferences[key]
        most = ringing_turns(shortest, half_array_m, params)
        rolled = {i: _rolled_m(j, i) for i in kept}
        for group in group_by_revolution(list(rolled.values()), (shortest, longest), params.revolution_tolerance_m):
            members = [kept[g] for g in group]
            strongest = max(members, key=lambda i: j.summaries[i].peak_ue)
            s0 = rolled[strongest]
            spans = []
            for turns in [t for n in range(1, most + 1) for t in (-n, n)]:
                near, far = sorted((s0 + turns * shortest, s0 + turns * longest))
                near -= params.revolution_tolerance_m
                far += params.revolution_tolerance_m
                if all(not near <= rolled[i] <= far for i in members):
                    spans.append((j.wheel.t_mid_s + near / j.wheel.speed_mps,
                                   j.wheel.t_mid_s + far / j.wheel.speed_mps))
            defects.append((j.summaries[strongest].peak_ue, key, strongest, spans))
    # Targets with a hit left to reject (most wheels have none); rejecting only removes hits.
    live = sorted(k for k in targets if len(judged[k].rejected) < len(judged[k].summaries))
    for peak, source, strongest, spans in sorted(defects, key=lambda d: (-d[0], d[1])):
        if strongest in judged[source].rejected:
            continue
        for key in [k for k in live if k != source]:
            if wheel_spacing_m(timing, key, source) > params.ringing_reach_m:
                continue
            j = judged[key]
            same_rail = j.wheel.rail == judged[source].wheel.rail
            strongest_ringing_ue = (params.ringing_ratio if same_rail else params.cross_ringing_ratio) * peak
            for i, hit in enumerate(j.summaries):
                if i in j.rejected or hit.peak_ue > strongest_ringing_ue:
                    continue
                for earliest, latest in spans:
                    if hit.t_start_s <= latest and earliest <= hit.t_stop_s:
                        j.rejected[i] = (f"ringing of the defect of axle {source[0]} {source[1]} "
                                         f"striking outside the array at {earliest:.3f}-{latest:.3f} s")
                        break


def wheel_result(j: Judged, diameter_m: float, circumference_m: tuple[float, float],
                 outliers: dict[str, int], basis: str, params: FlatParams,
                 sleepers_x_m: Sequence[float] | None = None) -> FlatWheelResult:
    """Defects, size estimates and evidence of one judged wheel.

    ``basis`` says in words what the limits and ideal response came from (evidence);
    ``sleepers_x_m`` (the layout's, m) lets the depth estimate use the impact's place in
    its sleeper bay.
    """
    wheel = j.wheel
    static = wheel.static_load_kN if math.isfinite(wheel.static_load_kN) else None
    # The depth relation was fitted to the load as the gratings see it (neighbours' share in).
    seen = wheel.seen_load_kN if math.isfinite(wheel.seen_load_kN) else None
    circumference = np.pi * diameter_m
    kept = [i for i in range(len(j.hits)) if i not in j.rejected]
    groups = group_by_revolution(np.array([wheel.speed_mps * (j.summaries[i].t_s - wheel.t_mid_s) for i in kept]),
                                 circumference_m, params.revolution_tolerance_m) if kept else []
    defects = []
    for group in groups:
        members = [kept[g] for g in group]
        strongest = max(members, key=lambda i: j.summaries[i].peak_ue)
        first = min(members, key=lambda i: j.summaries[i].t_s)
        peak = j.summaries[strongest].peak_ue
        amplitude = impact_amplitude_ue(j.peaks_by_grating[strongest], wheel.grating_ids, wheel.grating_x_m,
                                        wheel.position_m(j.summaries[strongest].t_s), params)
        impact_hz, slope_hz = hit_impact_frequencies_hz(wheel, j.summaries[strongest].t_s,
                                                        j.peaks_by_grating[strongest], params)
        size = flat_size(amplitude, wheel.speed_mps, seen, params, impact_hz=impact_hz, slope_hz=slope_hz,
                         sleeper_cosine=sleeper_cosine_at(wheel.position_m(j.summaries[strongest].t_s), sleepers_x_m)
                         if sleepers_x_m else None)
        s_first = wheel.speed_mps * (j.summaries[first].t_s - wheel.t_mid_s)
        defects.append(FlatDefect(
            t_hit_s=j.summaries[first].t_s,
            depth_mm=size.depth_mm,
            length_mm=flat_length_mm(size.depth_mm, diameter_m, size.kind),
            kind=size.kind,
            impact_kN=impact_kN(static, peak, params) if static is not None else None,
            tread_position_deg=float((360.0 * s_first / circumference) % 360.0),
            gratings=sorted({g for i in members for g in j.peaks_by_grating[i]})))
    crossing = {g: v for g, v in zip(wheel.grating_ids, wheel.crossing_loads_kN.tolist()) if math.isfinite(v)}
    candidates = ([max(crossing.values())] if crossing else []) + [
        d.impact_kN for d in defects if d.impact_kN is not None]
    peak_dynamic = max(candidates, default=None)
    evidence = {
        "speed_mps": wheel.speed_mps,
        "t_mid_s": wheel.t_mid_s,
        "savgol_passes": wheel.passes,
        "gratings_excluded": dict(sorted(wheel.excluded.items())),
        "limits_ue": dict(j.limits),
        "periodic_background_ue": j.background_ue if math.isfinite(j.background_ue) else None,
        "seen_load_kN": seen,  # what the depth relation takes (bench/flat_calibrate.py refits it)
        "crossing_loads_kN": crossing,
        "hits": [{"t_s": j.summaries[i].t_s,
                  "x_m": wheel.position_m(j.summaries[i].t_s),
                  "peak_ue": j.summaries[i].peak_ue,
                  "peak_ue_by_grating": j.peaks_by_grating[i],
                  "rejected": j.rejected.get(i)} for i in range(len(j.hits))],
        "defect_hits": [[kept[g] for g in group] for group in groups],
        "outlier_datasets_on_gratings": {g: outliers[g] for g in j.gratings_used if g in outliers},
        "judged_on": basis,
    }
    if len(j.gratings_used) < params.min_gratings:
        flat = FlatResult(status="insufficient_data", detected=False, gratings_used=j.gratings_used,
                          reason=f"{len(j.gratings_used)} usable foot gratings, need "
                                 f"{params.min_gratings}; excluded: "
                                 + (", ".join(f"{g} ({r})" for g, r in sorted(wheel.excluded.items()))
                                    or "none"))
    else:
        flat = FlatResult(status="judged", detected=bool(defects), defects=defects,
                          gratings_used=j.gratings_used)
    ratio = peak_dynamic / static if static and peak_dynamic is not None else None
    return FlatWheelResult(flat=flat, static_load_kN=static, peak_dynamic_load_kN=peak_dynamic,
                           dynamic_ratio=ratio, evidence=evidence)
