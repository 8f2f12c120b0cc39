"""Polygon detector for one passage: windows in, one polygon verdict per wheel out.

Steps (thesis section 5.3, notes section 4), per rail: resample every wheel's window onto a
shared wheel-position grid; per grating and channel, fit the round-wheel template of alike
wheels and keep the dynamic residual; combine the foot gratings' residuals into the wheel's
dynamic force along the array (``force.py``) and take its PI per order; judge that against
the train and the site baseline as a calibrated roughness level (``decision.py``); the
rosette, vertical and rail-base channels' thesis PI go with the verdict as evidence.
Healthy wheels are merged into the site baseline.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.polygon.alignment import WheelTrack, usable_strain, wheel_track
from pipeline.polygon.bands import band_rms, order_band_edges_per_m, polygonisation_index
from pipeline.polygon.channels import LAYOUTS, rail_channels
from pipeline.polygon.decision import (ChannelEvidence, ForceEvidence, WheelDecision, decide,
                                       excess_level_db, flag_levels, flag_orders, reference, train_statistics)
from pipeline.polygon.force import dynamic_force_fraction
from pipeline.polygon.grid import RailGrid, position_grid, resample_group
from pipeline.polygon.params import PolygonParams
from pipeline.polygon.quasi_static import fit_channels
from pipeline.polygon.state import PolygonSiteState, speed_bin
from schemas.layout import Layout
from schemas.messages import PassageRecord, PolygonResult, WheelWindow

WheelKey = tuple[int, str]
FORCE_LAYOUT = "wheel_force"


@dataclass(frozen=True)
class PolygonWheelResult:
    """Verdict of one wheel and the evidence behind it (JSON-able ``spectrum``)."""

    polygon: PolygonResult
    spectrum: dict


@dataclass
class _Wheel:
    window: WheelWindow
    diameter_m: float
    diameter_source: str
    track: WheelTrack | None
    strain_ue: dict[str, np.ndarray | None]  # group -> (frame_count, n_sensors), unusable gratings NaN
    sensor_ids: dict[str, list[str]]
    t0_s: dict[str, float]

    @property
    def key(self) -> WheelKey:
        return (self.window.header.axle_index, self.window.header.side)

    @property
    def speed_kmh(self) -> float | None:
        return None if self.track is None else self.track.speed_mps * 3.6


def _diameter(window: WheelWindow, train: dict | None, params: PolygonParams) -> tuple[float, str]:
    if window.header.wheel_diameter_m is not None:
        return window.header.wheel_diameter_m, "train.json"
    if train is not None and train.get("wheel_diameter_m") is not None:
        diameter = float(train["wheel_diameter_m"])
        if not 0.3 < diameter < 1.6:
            raise ValueError(f"train.json: wheel_diameter_m {diameter} m is not a plausible wheel diameter")
        return diameter, "train.json"
    if params.consist_default_diameter_m is not None:
        return params.consist_default_diameter_m, "consist_default"
    return params.nominal_diameter_m, "nominal"


def _prepare(layout: Layout, passage: PassageRecord, window: WheelWindow, train: dict | None,
             params: PolygonParams) -> _Wheel:
    excluded = {h.sensor_id for h in passage.sensor_health if h.status != "ok"}
    excluded |= {s.id for s in layout.sensors if s.faulty}
    diameter, source = _diameter(window, train, params)
    strain, ids, t0 = {}, {}, {}
    for g in window.header.groups:
        strain[g.group] = usable_strain(window, g.group, excluded, params.max_lost_fraction, params.max_lost_run_s)
        ids[g.group] = list(g.sensor_ids)
        t0[g.group] = g.t0_s
    return _Wheel(window, diameter, source, wheel_track(layout, window), strain, ids, t0)


def _neighbour_groups(wheels: list[_Wheel], passage: PassageRecord, params: PolygonParams) -> list[list[int]]:
    """Wheels whose neighbouring axles (within reach of the window) sit at the same distances.

    A rail grating also feels the axles around the wheel, so the leading and trailing axle of
    a bogie have different round-wheel responses; each set of alike wheels gets its own
    template.
    """
    reach = params.half_window_m + params.neighbour_reach_m
    axle_times = np.array([a.t_s for a in passage.axles])
    signatures: list[np.ndarray | None] = []
    for w in wheels:
        if w.track is None:
            signatures.append(None)
            continue
        offsets = w.track.speed_mps * (axle_times - w.window.header.t_center_s)
        signatures.append(np.sort(offsets[(np.abs(offsets) <= reach) & (np.abs(offsets) > 0.1)]))
    groups: list[tuple[np.ndarray, list[int]]] = []
    for i, signature in enumerate(signatures):
        if signature is None:
            continue
        for representative, members in groups:
            if representative.shape == signature.shape and np.all(
                    np.abs(representative - signature) <= params.neighbour_tolerance_m):
                members.append(i)
                break
        else:
            groups.append((signature, [i]))
    return [members for _, members in groups]


def _rail_grid(layout: Layout, rail: str, wheels: list[_Wheel], params: PolygonParams) -> RailGrid:
    # Every analysis window of every grating of the rail lies on the grid.
    all_x = [s.x_m for s in layout.sensors if s.rail == rail]
    reach = max(params.half_window_m, params.force_fit_half_window_m)
    x = position_grid(min(all_x) - reach, max(all_x) + reach, params.grid_spacing_m)
    strain, ids = {}, {}
    for group in sorted({s.group for s in layout.sensors if s.rail == rail}):
        ids[group] = [s.id for s in layout.sensors if s.rail == rail and s.group == group]
        per_wheel = [_columns_in_order(w, group, ids[group]) for w in wheels]
        t0 = np.array([w.t0_s.get(group, np.nan) for w in wheels])
        strain[group] = resample_group(x, [w.track for w in wheels], t0, layout.group(group).rate_hz, per_wheel)
    return RailGrid(x, strain, ids)


def _columns_in_order(wheel: _Wheel, group: str, ids: list[str]) -> np.ndarray | None:
    """The wheel's strain of a group with columns in the order of ``ids`` (NaN if absent)."""
    data = wheel.strain_ue.get(group)
    if data is None or wheel.sensor_ids[group] == ids:
        return data
    position = {sid: j for j, sid in enumerate(wheel.sensor_ids[group])}
    out = np.full((data.shape[0], len(ids)), np.nan)
    for k, sid in enumerate(ids):
        if sid in position:
            out[:, k] = data[:, position[sid]]
    return out


def _judgeable(wheels: list[_Wheel], length_m: float, rate_hz: float, params: PolygonParams
               ) -> tuple[np.ndarray, np.ndarray]:
    """Band edges per m (n_wheels, n_orders, 2) and which orders a record of ``length_m`` of
    travel sampled at ``rate_hz`` can judge (n_wheels, n_orders)."""
    orders = np.arange(1, params.max_order + 1)
    diameters = np.array([w.diameter_m for w in wheels])
    speeds = np.array([w.track.speed_mps for w in wheels])
    edges = order_band_edges_per_m(orders, diameters)
    cycles = length_m * (orders[None] - 0.5) / (np.pi * diameters[:, None])
    upper_hz = edges[..., 1] * speeds[:, None]
    return edges, (upper_hz <= params.max_band_fraction_of_rate * rate_hz) & (cycles >= params.min_cycles_in_window)


def _log10(values: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(values > 0, np.log10(values), np.nan)


def _references(wheels: list[_Wheel], log_pi: np.ndarray, key: str, state: PolygonSiteState,
                params: PolygonParams) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per wheel the (mu, sigma) reference of its speed bin, train blended with site."""
    stats = train_statistics(log_pi)
    cache: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    out = []
    for wheel in wheels:
        label = speed_bin(wheel.speed_kmh, params.speed_bin_ratio)
        if label not in cache:
            cache[label] = reference(stats, state.lookup(key, label, params.max_order),
                                     params.min_reference_wheels, params.site_memory_wheels,
                                     params.min_log_spread)
        out.append(cache[label])
    return out


def _layout_evidence(layout: Layout, rail: str, wheels: list[_Wheel], grid: RailGrid,
                     groups: list[list[int]], state: PolygonSiteState, params: PolygonParams
                     ) -> tuple[list[list[ChannelEvidence]], list[dict[str, float]]]:
    """Thesis PI of the rosette, vertical and rail-base channels of every wheel."""
    evidence: list[list[ChannelEvidence]] = [[] for _ in wheels]
    peaks: list[dict[str, float]] = [{} for _ in wheels]
    rate_per_m = 1.0 / grid.spacing_m
    channels, signals = [], []
    for channel in rail_channels(layout, rail, params.rail_base_bay_m):
        signal = channel.combine(grid.columns(channel.group))
        if signal is not None:
            channels.append(channel)
            signals.append(signal)
    if not channels:
        return evidence, peaks
    fits = fit_channels(signals, grid.x_m, [c.x_m for c in channels], params.half_window_m, groups,
                        params.min_template_wheels)
    for channel, fit in zip(channels, fits):
        edges, ok = _judgeable(wheels, 2 * params.half_window_m, layout.group(channel.group).rate_hz, params)
        pi = polygonisation_index(np.nan_to_num(fit.residual_ue.T), rate_per_m, edges, fit.peak_ue,
                                  params.dft_pad, params.edge_taper_fraction).T
        log_pi = np.where(ok & np.isfinite(fit.peak_ue)[:, None], _log10(pi), np.nan)
        for i, (mu, sigma) in enumerate(_references(wheels, log_pi, channel.key, state, params)):
            flags = flag_orders(log_pi[i], mu, sigma, params.z_threshold, params.ratio_threshold)
            evidence[i].append(ChannelEvidence(channel, log_pi[i], mu, sigma, flags))
            if np.isfinite(fit.peak_ue[i]):
                peaks[i][channel.key] = float(fit.peak_ue[i])
    return evidence, peaks


def _force_evidence(layout: Layout, rail: str, wheels: list[_Wheel], grid: RailGrid,
                    groups: list[list[int]], state: PolygonSiteState, params: PolygonParams
                    ) -> list[ForceEvidence | None]:
    """Wheel-force channel of every wheel (None where the foot array cannot give it)."""
    foot = sorted((s for s in layout.sensors if s.rail == rail and s.mount == "foot"), key=lambda s: s.x_m)
    if not foot:
        return [None] * len(wheels)
    columns = grid.columns(foot[0].group)
    fits = fit_channels([columns[s.id] for s in foot], grid.x_m, [s.x_m for s in foot],
                        params.force_fit_half_window_m, groups, params.min_template_wheels)
    x_lo, x_hi = foot[0].x_m - params.force_span_margin_m, foot[-1].x_m + params.force_span_margin_m
    inside = np.flatnonzero((grid.x_m >= x_lo - 1e-9) & (grid.x_m <= x_hi + 1e-9))
    span = slice(int(inside[0]), int(inside[-1]) + 1)
    force, coverage = dynamic_force_fraction(fits, np.array([s.x_m for s in foot]), grid.x_m,
                                             params.force_reach_m, span, params.force_min_weight_fraction,
                                             params.force_min_coverage)
    edges, ok = _judgeable(wheels, x_hi - x_lo, layout.group(foot[0].group).rate_hz, params)
    # A record with unmeasured stretches (lost end gratings) is a shorter record: Parseval over
    # the measured points only.
    with np.errstate(divide="ignore", invalid="ignore"):  # coverage 0: the row is NaN anyway
        pi = band_rms(np.nan_to_num(force.T), 1.0 / grid.spacing_m, edges, params.dft_pad).T
        pi /= np.sqrt(coverage)[:, None]
    log_pi = np.where(ok & np.isfinite(force).all(axis=1)[:, None], _log10(pi), np.nan)
    key = f"{FORCE_LAYOUT}/{rail}"
    orders = np.arange(1, params.max_order + 1)
    gains = params.calibration.gains(FORCE_LAYOUT, np.array([w.speed_kmh for w in wheels]), params.max_order,
                                     np.array([w.diameter_m for w in wheels]))
    out: list[ForceEvidence | None] = []
    for i, (mu, sigma) in enumerate(_references(wheels, log_pi, key, state, params)):
        if not np.isfinite(log_pi[i]).any():
            out.append(None)
            continue
        level = excess_level_db(log_pi[i], mu, gains[i])
        flags = flag_levels(log_pi[i], mu, level, orders, params.min_order_judged, params.min_level_db,
                            params.force_ratio_threshold)
        out.append(ForceEvidence(key, log_pi[i], mu, sigma, level, flags))
    return out


def detect_polygons(layout: Layout, passage: PassageRecord, windows: list[WheelWindow],
                    params: PolygonParams, state: PolygonSiteState | None, train: dict | None = None
                    ) -> tuple[dict[WheelKey, PolygonWheelResult], PolygonSiteState]:
    """Judge every wheel of a passage for polygonisation.

    Parameters
    ----------
    layout : Layout
        The site's sensor layout the windows were made with.
    passage : PassageRecord
        The passage (sensor health marks gratings not to use).
    windows : list of WheelWindow
        One per wheel of the passage.
    params : PolygonParams
    state : PolygonSiteState or None
        Healthy-wheel baselines learned from earlier trains at the site.
    train : dict, optional
        ``trackside.train/1`` facts (``wheel_diameter_m``).

    Returns
    -------
    results : dict
        (axle_index, side) -> :class:`PolygonWheelResult`.
    new_state : PolygonSiteState
        ``state`` with this train's healthy wheels merged in.
    """
    state = state or PolygonSiteState()
    wheels = [_prepare(layout, passage, w, train, params)
              for w in sorted(windows, key=lambda w: (w.header.axle_index, w.header.side))]
    evidence: dict[WheelKey, list[ChannelEvidence]] = {w.key: [] for w in wheels}
    peaks: dict[WheelKey, dict[str, float]] = {w.key: {} for w in wheels}
    force: dict[WheelKey, ForceEvidence | None] = {w.key: None for w in wheels}
    for rail in sorted({w.window.header.rail for w in wheels}):
        on_rail = [w for w in wheels if w.window.header.rail == rail and w.track is not None]
        if not on_rail:
            continue
        groups = _neighbour_groups(on_rail, passage, params)
        grid = _rail_grid(layout, rail, on_rail, params)
        layout_evidence, layout_peaks = _layout_evidence(layout, rail, on_rail, grid, groups, state, params)
        wheel_force = _force_evidence(layout, rail, on_rail, grid, groups, state, params)
        for w, e, p, f in zip(on_rail, layout_evidence, layout_peaks, wheel_force):
            evidence[w.key], peaks[w.key], force[w.key] = e, p, f

    decisions = {w.key: decide(force[w.key], params.min_order_judged, params.max_order) if w.track else None
                 for w in wheels}
    leaks = _neighbour_leaks(wheels, decisions, params)
    results: dict[WheelKey, PolygonWheelResult] = {}
    observations: dict[tuple[str, str], list[np.ndarray]] = {}
    for wheel in wheels:
        decision = decisions[wheel.key]
        if wheel.key in leaks:
            polygon = PolygonResult(status="judged", detected=False, diameter_source=wheel.diameter_source,
                                    reason=leaks[wheel.key])
        else:
            polygon = _verdict(wheel, decision, params)
        results[wheel.key] = PolygonWheelResult(polygon, _spectrum(wheel, evidence[wheel.key], force[wheel.key],
                                                                   peaks[wheel.key], params))
        if polygon.status == "judged" and not polygon.detected:
            bin_label = speed_bin(wheel.speed_kmh, params.speed_bin_ratio)
            channels = [(e.channel.key, e.log_pi) for e in evidence[wheel.key]]
            channels.append((force[wheel.key].key, force[wheel.key].log_pi))
            for key, log_pi in channels:
                observations.setdefault((key, bin_label), []).append(log_pi)
    new_state = state.merged({k: np.array(v) for k, v in observations.items()}, params.site_memory_wheels)
    return results, new_state


def _neighbour_leaks(wheels: list[_Wheel], decisions: dict[WheelKey, WheelDecision | None],
                     params: PolygonParams) -> dict[WheelKey, str]:
    """Detections that are a neighbouring wheel's polygon seen through the rail.

    The foot gratings weighed into a wheel's force still feel its bogie mate through the tail
    of the influence line, so a strong polygon shows, about 20 dB down, at the same order in
    its neighbour's force.  A detection is withdrawn when a wheel on the same rail within
    reach is detected at that order (+-order_tolerance) with ``neighbour_leak_energy_ratio``
    times its excess energy.
    """
    reach = params.half_window_m + params.neighbour_reach_m
    detected = [w for w in wheels if decisions[w.key] is not None and decisions[w.key].detected]
    out: dict[WheelKey, str] = {}
    for w in detected:
        mine = decisions[w.key]
        for other in detected:
            theirs = decisions[other.key]
            if (other is w or other.window.header.rail != w.window.header.rail
                    or abs(theirs.order - mine.order) > params.order_tolerance):
                continue
            distance = w.track.speed_mps * abs(other.window.header.t_center_s - w.window.header.t_center_s)
            if distance <= reach and theirs.energy >= params.neighbour_leak_energy_ratio * mine.energy:
                out[w.key] = (f"order {mine.order} response attributed to axle {other.key[0]}'s polygon "
                              f"{distance:.1f} m away ({theirs.energy / mine.energy:.0f}x the energy)")
                break
    return out


def _verdict(wheel: _Wheel, decision: WheelDecision | None, params: PolygonParams) -> PolygonResult:
    source = wheel.diameter_source
    if decision is None:
        return PolygonResult(status="insufficient_data", detected=False, diameter_source=source,
                             reason="wheel speed unknown")
    if decision.detected:
        return PolygonResult(status="judged", detected=True, order=decision.order,
                             level_db=round(decision.level_db, 1), diameter_source=source,
                             reason=f"order {decision.order} at {decision.level_db:.1f} dB re 1 um on the "
                                    f"wheel force from the foot array ({wheel.speed_kmh:.0f} km/h)")
    if decision.uncovered_orders:
        orders = decision.uncovered_orders
        span = f"{orders[0]}-{orders[-1]}" if len(orders) > 1 else str(orders[0])
        return PolygonResult(status="insufficient_data", detected=False, diameter_source=source,
                             reason=f"orders {span} not judged: wheel force not measurable (lost foot "
                                    f"gratings, short window, or too few comparable wheels at this speed)")
    return PolygonResult(status="judged", detected=False, diameter_source=source)


def _listed(values: np.ndarray, digits: int = 6) -> list[float | None]:
    return np.where(np.isfinite(values), np.round(values, digits), None).tolist()


def _spectrum(wheel: _Wheel, evidence: list[ChannelEvidence], force: ForceEvidence | None,
              peaks: dict[str, float], params: PolygonParams) -> dict:
    layouts: dict[str, dict] = {name: {} for name in LAYOUTS}
    for e in evidence:
        layouts[e.channel.layout][e.channel.name] = {
            "pi": _listed(np.where(e.judgeable, 10.0 ** e.log_pi, np.nan), 7),
            "reference_pi": _listed(10.0 ** e.mu, 7),
            "flagged_orders": [int(h) + 1 for h in np.flatnonzero(e.flags)],
            "quasi_static_peak_ue": peaks.get(e.channel.key),
        }
    wheel_force = None if force is None else {
        "pi": _listed(np.where(force.judgeable, 10.0 ** force.log_pi, np.nan), 7),
        "reference_pi": _listed(10.0 ** force.mu, 7),
        "level_db": _listed(force.level_db, 2),
        "flagged_orders": [int(h) + 1 for h in np.flatnonzero(force.flags)],
    }
    return {
        "orders": list(range(1, params.max_order + 1)),
        "speed_kmh": None if wheel.speed_kmh is None else round(wheel.speed_kmh, 3),
        "diameter_m": wheel.diameter_m,
        "diameter_source": wheel.diameter_source,
        "alignment": None if wheel.track is None else wheel.track.source,
        "calibration": params.calibration.version,
        "wheel_force": wheel_force,
        "layouts": layouts,
    }
