"""Ideal round-wheel response fused over a passage's wheels, and the normalised strain.

After the high-pass, a round wheel still leaves a residual at every grating: the kink of
the influence line under the wheel and the bay's support pattern.  It is the same shape
along u (wheel distance past the grating) for every wheel, scaled by the wheel's load, and
the cut-off fixed along the rail keeps it the same at every speed.  Per grating, the median
over the rail's wheels of residual / seen load (the crossing load with its neighbours' share
in: :attr:`~pipeline.flat.wheel.PreparedWheel.seen_load_kN`) against u is that ideal response (a flat
hits one wheel at one u and does not move the median); subtracting it, scaled by each
wheel's own load, leaves the normalised strain of thesis Eq. 5.1.

The site keeps each grating's ideal response learned over earlier passages
(:func:`blended_ideals`, :func:`site_ideal_responses`), so a wheel can be judged before the
rest of its train has arrived.
"""

from __future__ import annotations

import numpy as np

from pipeline.flat.nan_median import nan_median
from pipeline.flat.stacking import ELEMENTWISE_SAMPLES, cache_sized_chunks
from pipeline.flat.state import IDEAL_DECIMALS, FlatSiteState, LearnedIdeal, ideal_grid
from pipeline.flat.wheel import PreparedWheel


def _nan_padded(n_rows: int, n_columns: int) -> np.ndarray:
    """An uninitialised (n_rows + 2, n_columns) array with NaN in its first and last rows (see :func:`_sample_columns`)."""
    padded = np.empty((n_rows + 2, n_columns))
    padded[0] = padded[-1] = np.nan
    return padded


def _sample_columns(padded: np.ndarray, rows: np.ndarray, columns: np.ndarray | None = None) -> np.ndarray:
    """Linear interpolation of columns of values at fractional ``rows``; NaN outside [0, n - 1).

    The values come with a row of NaN before and after them (:func:`_nan_padded`): a sample
    outside them reads one of those rows, so it needs no mask of its own.

    Parameters
    ----------
    padded : ndarray, shape (n + 2, m_all)
        NaN, the (n, m_all) values, NaN.
    rows : ndarray, shape (k, m)
        Fractional row index into the values per output sample and column; overwritten.
    columns : ndarray of int, shape (m,), optional
        Which column of the values each column of ``rows`` reads; all m_all = m in order
        by default.

    Returns
    -------
    ndarray, shape (k, m)
    """
    n, m_all = padded.shape[0] - 2, padded.shape[1]
    base = np.floor(rows)
    np.clip(base, -1, n - 1, out=base)  # -1 and n - 1 read a NaN row
    frac = np.subtract(rows, base, out=rows)  # base holds whole numbers
    # Flat indices into the raveled values: one 1-D take is cheaper than 2-D fancy indexing.
    at = base.astype(np.intp)
    at *= m_all
    at += m_all + (np.arange(rows.shape[1]) if columns is None else columns)  # past the leading NaN row
    flat = np.ascontiguousarray(padded).ravel()
    after = flat[m_all:].take(at)  # the next row's value
    after *= frac
    out = flat.take(at)
    out *= np.subtract(1.0, frac, out=frac)
    out += after
    return out


def fuse_ideal_responses(wheels: list[PreparedWheel], own_zone_m: float,
                         min_wheels: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Ideal high-pass residual per kN of every grating seen by at least ``min_wheels`` wheels.

    Parameters
    ----------
    wheels : list of PreparedWheel
        Wheels of one rail in one passage.
    own_zone_m : float
        Half-length (m) of the grid in u.
    min_wheels : int

    Returns
    -------
    dict of grating id to (grid_m, ideal_ue_per_kN)
        Each of shape (n_grid,); u grid in metres, residual in microstrain per kN.
    """
    loaded = [w for w in wheels if np.isfinite(w.seen_load_kN) and w.seen_load_kN > 0
              and w.grating_ids]
    if not loaded:
        return {}
    step = min(w.speed_mps for w in loaded) / max(w.rate_hz for w in loaded)
    grid = np.arange(-own_zone_m, own_zone_m + 0.5 * step, step)
    ids = sorted({g for w in loaded for g in w.grating_ids})
    column_of = {g: i for i, g in enumerate(ids)}
    stack = np.full((len(loaded), grid.size, len(ids)), np.nan)
    # Wheels with as many segment rows are interpolated together, in cache-sized chunks.
    by_rows: dict[int, list[int]] = {}
    for k, w in enumerate(loaded):
        by_rows.setdefault(w.u_m.shape[0], []).append(k)
    for same_rows in by_rows.values():
        for members in cache_sized_chunks(same_rows, [grid.size * len(loaded[k].grating_ids) for k in same_rows],
                                          ELEMENTWISE_SAMPLES):
            widths = [len(loaded[k].grating_ids) for k in members]
            values = _nan_padded(loaded[members[0]].residual_ue.shape[0], sum(widths))
            np.concatenate([loaded[k].residual_ue for k in members], axis=1, out=values[1:-1])
            values /= np.repeat([loaded[k].seen_load_kN for k in members], widths)
            # u is linear in the segment row: u[i, j] = u[0, j] + i * du.
            rows = np.subtract.outer(grid, np.concatenate([loaded[k].u_m[0] for k in members]))
            rows /= np.repeat([loaded[k].speed_mps / loaded[k].rate_hz for k in members], widths)
            sampled = _sample_columns(values, rows)
            lo = 0
            for k in members:
                w = loaded[k]
                hi = lo + len(w.grating_ids)
                first = column_of[w.grating_ids[0]]
                if ids[first:first + len(w.grating_ids)] == list(w.grating_ids):
                    columns = slice(first, first + len(w.grating_ids))  # a view: no scatter
                else:
                    columns = [column_of[g] for g in w.grating_ids]
                stack[k][:, columns] = sampled[:, lo:hi]
                lo = hi
    finite = np.isfinite(stack)
    seen_by = finite.any(axis=1).sum(axis=0)
    median, _ = nan_median(stack, 0, finite)
    return {g: (grid, median[:, i]) for g, i in column_of.items() if seen_by[i] >= min_wheels}


def normalised_strains(wheels: list[PreparedWheel], ideal: dict[str, tuple[np.ndarray, np.ndarray]],
                       own_zone_m: float) -> list[np.ndarray]:
    """Normalised strain of each wheel, shape (n_seg, n_g) each; NaN outside its own zone and where lost.

    Gratings without an ideal response keep the plain high-pass residual.  The ideal curves
    are stacked once for all ``wheels`` (one table per curve length).
    """
    columns_by_length: dict[int, dict[str, int]] = {}
    for gid, (_, curve) in ideal.items():
        column_of = columns_by_length.setdefault(curve.size, {})
        column_of[gid] = len(column_of)
    # By curve length: the (n_grid, n_curves) table of the curves and each grating's column in it.
    tables = {}
    for n, column_of in columns_by_length.items():
        tables[n] = _nan_padded(n, len(column_of)), column_of
        np.stack([ideal[g][1] for g in column_of], axis=1, out=tables[n][0][1:-1])
    results: list[np.ndarray | None] = [None] * len(wheels)
    # Wheels whose rows and template share a shape are corrected in one pass over all their
    # columns: each column gets the numbers it gets alone.
    groups: dict[tuple, list[tuple[int, list[int], np.ndarray]]] = {}
    columns_of: dict[tuple[str, ...], tuple[list[int], np.ndarray]] = {}  # most wheels of a rail share their gratings
    for k, wheel in enumerate(wheels):
        if wheel.grating_ids not in columns_of:
            with_ideal = [j for j, g in enumerate(wheel.grating_ids) if g in ideal]
            columns_of[wheel.grating_ids] = with_ideal, np.array(
                [tables[ideal[wheel.grating_ids[j]][1].size][1][wheel.grating_ids[j]] for j in with_ideal], dtype=int)
        with_ideal, columns = columns_of[wheel.grating_ids]
        if with_ideal and np.isfinite(wheel.seen_load_kN):
            grid, curve = ideal[wheel.grating_ids[with_ideal[0]]]
            key = (wheel.u_m.shape[0], curve.size, float(grid[0]), float(grid[1] - grid[0]))
            groups.setdefault(key, []).append((k, with_ideal, columns))
    for (n_seg, size, grid_start, grid_step), group in groups.items():
        for members in cache_sized_chunks(group, [n_seg * len(w) for _, w, _ in group], ELEMENTWISE_SAMPLES):
            every = [len(with_ideal) == len(wheels[k].grating_ids) for k, with_ideal, _ in members]
            stacked = lambda name: np.hstack([getattr(wheels[k], name) if all_ideal  # noqa: E731
                                              else getattr(wheels[k], name)[:, with_ideal]
                                              for (k, with_ideal, _), all_ideal in zip(members, every)])
            rows = stacked("u_m")
            outside = np.abs(rows) > own_zone_m
            rows -= grid_start
            rows /= grid_step
            widths = [len(with_ideal) for _, with_ideal, _ in members]
            correction = _sample_columns(tables[size][0], rows, np.concatenate([c for _, _, c in members]))
            # Zero where the ideal is unknown (not seen yet) and outside its grid.
            np.copyto(correction, 0.0, where=np.isnan(correction))
            correction *= np.repeat([wheels[k].seen_load_kN for k, _, _ in members], widths)
            # Wheels with an ideal at every grating: their normalised strain is a view of one array.
            normalised = np.subtract(stacked("residual_ue"), correction, out=correction)
            normalised[outside] = np.nan
            for (k, with_ideal, _), all_ideal, lo, hi in zip(members, every, np.cumsum([0] + widths[:-1]).tolist(),
                                                             np.cumsum(widths).tolist()):
                if all_ideal:
                    results[k] = normalised[:, lo:hi]
                else:
                    results[k] = wheels[k].residual_ue.copy()
                    results[k][:, with_ideal] = normalised[:, lo:hi]
                    results[k][np.abs(wheels[k].u_m) > own_zone_m] = np.nan
    for k, wheel in enumerate(wheels):
        if results[k] is None:
            results[k] = wheel.residual_ue.copy()
            results[k][np.abs(wheel.u_m) > own_zone_m] = np.nan
    return results


def site_ideal_responses(state: FlatSiteState, own_zone_m: float) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The site's learned ideal responses in the form :func:`normalised_strains` takes.

    Empty when none was learned or it was learned with another own zone (its grid would
    not cover the zone judged now).  NaN where no passage has seen that u.
    """
    if state.ideal_half_length_m is None or not np.isclose(state.ideal_half_length_m, own_zone_m):
        return {}
    grid = state.ideal_grid_m()
    return {g: (grid, ideal.curve()) for g, ideal in state.ideals.items()}


def passage_ideal_weight(wheels: list[PreparedWheel], reference_load_kN: float) -> float:
    """What one rail's fused ideal is worth, in wheels at ``reference_load_kN``.

    The ideal is a residual per kN: each wheel's share of it has noise proportional to
    1 / load, so a median over n wheels of median load P counts as n (P / P_ref)^2 wheels.
    """
    loads = np.array([w.seen_load_kN for w in wheels if w.grating_ids and np.isfinite(w.seen_load_kN)
                      and w.seen_load_kN > 0])
    if loads.size == 0:
        return 0.0
    return float(loads.size * (np.median(loads) / reference_load_kN) ** 2)


def blended_ideals(state: FlatSiteState, site_ideal: dict[str, tuple[np.ndarray, np.ndarray]],
                   passage_ideal: dict[str, tuple[np.ndarray, np.ndarray]], weights: dict[str, float],
                   own_zone_m: float, memory_wheels: float) -> tuple[float, dict[str, LearnedIdeal]]:
    """The site's ideal responses after one more passage.

    Each grating's passage median (:func:`fuse_ideal_responses`, already robust to the
    passage's flat wheels) is resampled onto the state's fixed u grid and blended into the
    stored curve as a weighted running mean, the passage weighing ``weights[g]``
    (:func:`passage_ideal_weight`) against the stored weight capped at ``memory_wheels``:
    one odd passage moves the curve by at most its share, slow changes are still followed.
    ``site_ideal`` is :func:`site_ideal_responses` of ``state`` and ``own_zone_m`` (the stored
    curves as arrays, converted once per passage).

    Returns
    -------
    half_length_m : float
        Half-length (m) of the grid (the own zone).
    ideals : dict of grating id to LearnedIdeal
    """
    if state.ideal_half_length_m is not None and np.isclose(state.ideal_half_length_m, own_zone_m):
        stored = dict(state.ideals)
        grid = state.ideal_grid_m()
    else:
        stored = {}
        grid = ideal_grid(own_zone_m, state.ideal_step_m)
    # The gratings this passage adds to, blended all at once (one row each).
    chosen = []  # (grating id, u, curve, where seen, passage weight)
    for gid, (u, curve) in sorted(passage_ideal.items()):
        seen = np.isfinite(curve)
        weight = weights.get(gid, 0.0)
        if seen.sum() >= 2 and weight > 0:
            chosen.append((gid, u, curve, seen, weight))
    if not chosen:
        return float(grid[-1]), stored
    new = np.array([np.interp(grid, u[seen], curve[seen], left=np.nan, right=np.nan)
                    for _, u, curve, seen, _ in chosen])
    old = [stored.get(gid) for gid, *_ in chosen]
    # A grating never learned before is all NaN (None) and takes the passage's curve.
    unseen = np.full(grid.size, np.nan)
    previous = np.array([site_ideal[gid][1] if o is not None else unseen for (gid, *_), o in zip(chosen, old)])
    weight = np.array([w for *_, w in chosen])
    kept = np.array([min(o.weight, memory_wheels) if o is not None else 0.0 for o in old])
    share = (weight / (kept + weight))[:, None]
    blended = np.where(np.isnan(previous), new,
                       np.where(np.isnan(new), previous, previous + share * (new - previous)))
    rounded = np.round(blended, IDEAL_DECIMALS)
    stored.update(zip([gid for gid, *_ in chosen], LearnedIdeal.of_curves((kept + weight).tolist(), rounded)))
    return float(grid[-1]), stored
