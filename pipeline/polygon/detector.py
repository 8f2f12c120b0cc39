"""Polygon detector for one passage: windows in, one polygon verdict per wheel out.

Steps (thesis section 5.3, notes section 4): per rail and channel, cut every wheel's window
by position, remove the round-wheel template, compute PI for orders 1..max_order; compare
each wheel with its train and the site baseline; decide, name the dominant order, estimate
the level from the calibration; merge the healthy wheels into the site baseline.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.polygon.alignment import WheelTrack, group_times, usable_columns, wheel_track
from pipeline.polygon.bands import order_band_edges_hz, polygonisation_index
from pipeline.polygon.channels import LAYOUTS, Channel, rail_channels
from pipeline.polygon.decision import (ChannelEvidence, WheelDecision, decide, flag_orders, reference,
                                       train_statistics)
from pipeline.polygon.params import PolygonParams
from pipeline.polygon.quasi_static import ChannelWindow, build_template, cut_window, fit_template
from pipeline.polygon.state import PolygonSiteState, speed_bin
from schemas.layout import Layout
from schemas.messages import PassageRecord, PolygonResult, WheelWindow

WheelKey = tuple[int, str]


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
    columns: dict[str, dict[str, np.ndarray]]
    times_s: dict[str, np.ndarray]
    rates_hz: dict[str, float]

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
    columns, times, rates = {}, {}, {}
    for g in window.header.groups:
        columns[g.group] = usable_columns(window, g.group, excluded, params.max_lost_fraction,
                                          params.max_lost_run_s)
        times[g.group] = group_times(window, g.group)
        rates[g.group] = g.rate_hz
    foot_group = next((s.group for s in layout.sensors if s.mount == "foot"), None)
    foot = columns.get(foot_group, {}) if foot_group else {}
    track = wheel_track(layout, window, foot, times.get(foot_group, np.empty(0)))
    return _Wheel(window, diameter, source, track, columns, times, rates)


def _channel_window(wheel: _Wheel, channel: Channel, params: PolygonParams) -> ChannelWindow | None:
    if wheel.track is None:
        return None
    signal = channel.combine(wheel.columns.get(channel.group, {}))
    if signal is None:
        return None
    return cut_window(wheel.times_s[channel.group], signal, wheel.track.time_over(channel.x_m),
                      wheel.track.speed_mps, wheel.rates_hz[channel.group], params.half_window_m)


def _judgeable_orders(wheel: _Wheel, rate_hz: float, params: PolygonParams) -> tuple[np.ndarray, np.ndarray]:
    orders = np.arange(1, params.max_order + 1)
    edges = order_band_edges_hz(orders, wheel.track.speed_mps, wheel.diameter_m)
    cycles = 2 * params.half_window_m * (orders - 0.5) / (np.pi * wheel.diameter_m)
    ok = (edges[:, 1] <= params.max_band_fraction_of_rate * rate_hz) & (cycles >= params.min_cycles_in_window)
    return edges, ok


def _channel_log_pi(wheels: list[_Wheel], groups: list[list[int]], channel: Channel, params: PolygonParams
                    ) -> tuple[np.ndarray, np.ndarray]:
    """log10 PI (n_wheels, n_orders), NaN where not measurable, and quasi-static peaks (n_wheels,).

    ``groups``: indices of wheels with the same neighbouring axles, which share a template.
    """
    log_pi = np.full((len(wheels), params.max_order), np.nan)
    peaks = np.full(len(wheels), np.nan)
    cut = [_channel_window(w, channel, params) for w in wheels]
    limit = params.half_window_m / 10
    for group in groups:
        present = [i for i in group if cut[i] is not None]
        if len(present) < params.min_template_wheels:
            continue
        windows = [cut[i] for i in present]
        template = build_template(windows)
        if template is None:
            continue
        # Second pass: rebuild the template with each wheel's residual misalignment removed.
        shifts = np.array([fit_template(w, template)[2] for w in windows])
        template = build_template(windows, np.clip(shifts, -limit, limit))
        for i, w in zip(present, windows):
            residual, peak, _ = fit_template(w, template)
            if not peak > 0:
                continue
            edges, ok = _judgeable_orders(wheels[i], w.rate_hz, params)
            pi = polygonisation_index(residual, w.rate_hz, edges, peak, params.dft_pad,
                                      params.edge_taper_fraction)
            with np.errstate(divide="ignore"):
                log_pi[i] = np.where(ok & (pi > 0), np.log10(pi), np.nan)
            peaks[i] = peak
    return log_pi, peaks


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
    observations: dict[tuple[str, str], list[np.ndarray]] = {}
    for rail in sorted({w.window.header.rail for w in wheels}):
        on_rail = [w for w in wheels if w.window.header.rail == rail]
        groups = _neighbour_groups(on_rail, passage, params)
        for channel in rail_channels(layout, rail, params.rail_base_bay_m):
            log_pi, channel_peaks = _channel_log_pi(on_rail, groups, channel, params)
            stats = train_statistics(log_pi)
            references: dict[str, tuple[np.ndarray, np.ndarray]] = {}
            for i, wheel in enumerate(on_rail):
                if wheel.track is None:
                    continue
                bin_label = speed_bin(wheel.speed_kmh, params.speed_bin_ratio)
                if bin_label not in references:
                    references[bin_label] = reference(
                        stats, state.lookup(channel.key, bin_label, params.max_order),
                        params.min_reference_wheels, params.site_memory_wheels, params.min_log_spread)
                mu, sigma = references[bin_label]
                flags = flag_orders(log_pi[i], mu, sigma, params.z_threshold, params.ratio_threshold)
                evidence[wheel.key].append(ChannelEvidence(channel, log_pi[i], mu, sigma, flags))
                if np.isfinite(channel_peaks[i]):
                    peaks[wheel.key][channel.key] = float(channel_peaks[i])

    decisions = {w.key: decide(evidence[w.key], params.min_agreeing, params.order_tolerance,
                               params.min_order_judged, params.max_order) if w.track else None
                 for w in wheels}
    leaks = _neighbour_leaks(wheels, decisions, params)
    results: dict[WheelKey, PolygonWheelResult] = {}
    for wheel in wheels:
        decision = decisions[wheel.key]
        if wheel.key in leaks:
            polygon = PolygonResult(status="judged", detected=False, diameter_source=wheel.diameter_source,
                                    reason=leaks[wheel.key])
        else:
            polygon = _verdict(wheel, decision, evidence[wheel.key], params)
        results[wheel.key] = PolygonWheelResult(polygon, _spectrum(wheel, evidence[wheel.key],
                                                                   peaks[wheel.key], decision, params))
        if polygon.status == "judged" and not polygon.detected:
            bin_label = speed_bin(wheel.speed_kmh, params.speed_bin_ratio)
            for e in evidence[wheel.key]:
                observations.setdefault((e.channel.key, bin_label), []).append(e.log_pi)
    new_state = state.merged({k: np.array(v) for k, v in observations.items()}, params.site_memory_wheels)
    return results, new_state


def _neighbour_leaks(wheels: list[_Wheel], decisions: dict[WheelKey, WheelDecision | None],
                     params: PolygonParams) -> dict[WheelKey, str]:
    """Detections that are a neighbouring wheel's polygon seen through the rail.

    A grating still feels the wheel's bogie mate at the window's edges, so a strong polygon
    shows, about 11 dB down, at the same order on its neighbour.  A detection is withdrawn
    when a wheel on the same rail within reach is detected at that order (+-order_tolerance)
    with ``neighbour_leak_energy_ratio`` times its excess energy.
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


def _verdict(wheel: _Wheel, decision: WheelDecision | None, evidence: list[ChannelEvidence],
             params: PolygonParams) -> PolygonResult:
    source = wheel.diameter_source
    if decision is None:
        return PolygonResult(status="insufficient_data", detected=False, diameter_source=source,
                             reason="wheel speed unknown")
    if decision.detected:
        level, reason = _level(wheel, decision, evidence, params)
        return PolygonResult(status="judged", detected=True, order=decision.order, level_db=level,
                             diameter_source=source, reason=reason)
    if decision.uncovered_orders:
        return PolygonResult(status="insufficient_data", detected=False, diameter_source=source,
                             reason=_uncovered_reason(decision.uncovered_orders, evidence))
    return PolygonResult(status="judged", detected=False, diameter_source=source)


def _level(wheel: _Wheel, decision: WheelDecision, evidence: list[ChannelEvidence],
           params: PolygonParams) -> tuple[float | None, str]:
    h = decision.order
    levels = []
    for e in evidence:
        if e.channel.name not in decision.agreeing.get(e.channel.layout, []):
            continue
        triplet = e.excess_squared()[max(h - 2, 0):h + 1]
        if not np.isfinite(triplet).any():
            continue
        level = params.calibration.level_db(e.channel.position_class, h, wheel.speed_kmh,
                                            float(np.sqrt(np.nansum(triplet))))
        if level is not None:
            levels.append(level)
    agreeing = "; ".join(f"{layout}: {', '.join(names)}" for layout, names in decision.agreeing.items())
    if not levels:
        return None, f"order {h} on {agreeing}; level not calibrated at {wheel.speed_kmh:.0f} km/h"
    return float(np.median(levels)), f"order {h} on {agreeing}"


def _uncovered_reason(orders: list[int], evidence: list[ChannelEvidence]) -> str:
    span = f"{orders[0]}-{orders[-1]}" if len(orders) > 1 else str(orders[0])
    if not evidence or not any(np.isfinite(e.log_pi).any() for e in evidence):
        return f"orders {span} not judged: no usable channel (lost gratings, short window or too few wheels)"
    return (f"orders {span} not judged: too few usable channels or comparable wheels at this speed "
            f"and sample rate")


def _spectrum(wheel: _Wheel, evidence: list[ChannelEvidence], peaks: dict[str, float],
              decision: WheelDecision | None, params: PolygonParams) -> dict:
    def listed(values: np.ndarray, digits: int = 6) -> list[float | None]:
        rounded = np.round(values, digits).tolist()
        return [v if math.isfinite(v) else None for v in rounded]

    layouts: dict[str, dict] = {name: {} for name in LAYOUTS}
    for e in evidence:
        layouts[e.channel.layout][e.channel.name] = {
            "pi": listed(np.where(e.judgeable, 10.0 ** e.log_pi, np.nan), 7),
            "reference_pi": listed(10.0 ** e.mu, 7),
            "flagged_orders": [int(h) + 1 for h in np.flatnonzero(e.flags)],
            "quasi_static_peak_ue": peaks.get(e.channel.key),
        }
    return {
        "orders": list(range(1, params.max_order + 1)),
        "speed_kmh": None if wheel.speed_kmh is None else round(wheel.speed_kmh, 3),
        "diameter_m": wheel.diameter_m,
        "diameter_source": wheel.diameter_source,
        "alignment": None if wheel.track is None else wheel.track.source,
        "calibration": params.calibration.version,
        "agreeing": {} if decision is None else decision.agreeing,
        "layouts": layouts,
    }
