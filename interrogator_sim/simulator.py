"""The simulated interrogator: a time-ordered stream of wavelength blocks and passage truth."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import uniform_filter1d
from scipy.signal import fftconvolve

from interrogator_sim.endless import endless_trains
from interrogator_sim.fleet import fleet_trains
from interrogator_sim.influence import InfluenceTable, influence_table
from interrogator_sim.passage import APPROACH_M, ArrayGeometry, TrainPassage
from interrogator_sim.readout import Readout
from interrogator_sim.scenario import Scenario, ScenarioError
from interrogator_sim.track import CURVATURE_NODES, ELEMENT_M, RAIL, impulse_responses
from interrogator_sim.wheel_rail import IMPULSE_DT_S
from schemas.layout import Layout, default_layout
from schemas.truth import PassageTruth

COMPUTE_CHUNK_S = 1.0  # strain is computed in chunks this long, then cut into blocks
QUANTUM_PM = 0.01  # read-out resolution


@dataclass(frozen=True, eq=False)
class SimBlock:
    """Consecutive samples of one sampling group.

    Attributes
    ----------
    group : str
    first_sample_index : int
        Index of the first sample on the group clock (sample k is at k / rate_hz).
    t0_s : float
        Time of the first sample, s on the simulator clock.
    wavelengths_nm : ndarray, shape (n, n_sensors_of_group), float64
        Columns in ``layout.sensors_in(group)`` order; NaN where a peak was lost.
    """

    group: str
    first_sample_index: int
    t0_s: float
    wavelengths_nm: np.ndarray


@dataclass(frozen=True)
class TrainApproach:
    """A train describer's notice: an identified train is on its way to the array.

    Attributes
    ----------
    train_index : int
        Index of the train in the scenario.
    t_announce_s : float
        When the notice is given, s on the simulator clock.
    t_expected_s : float
        When the train's leading axle reaches the first grating, s on the simulator clock.
    train : dict
        ``trackside.train/1`` facts (train_id, wheel_diameter_m, axles_per_vehicle,
        vehicle_type when the scenario names one).
    """

    train_index: int
    t_announce_s: float
    t_expected_s: float
    train: dict


@dataclass
class _Group:
    name: str
    index: int
    rate_hz: float
    sensor_ids: list[str]
    rails: np.ndarray  # shape (n_sensors,), 0 north / 1 south
    x_m: np.ndarray  # shape (n_sensors,)
    is_foot: np.ndarray  # shape (n_sensors,), bool
    rosette_sign: np.ndarray  # shape (n_sensors,): +-1 for a +-45 deg web rosette, else 0
    influence: InfluenceTable
    rail_influence: tuple[InfluenceTable, InfluenceTable]  # rows of the sensors on each rail
    readout: Readout


class Simulator:
    """Simulate the interrogator for a scenario.

    Parameters
    ----------
    scenario : Scenario
        From :func:`~interrogator_sim.load_scenario`.
    layout : Layout, optional
        Sensor layout (default: :func:`schemas.layout.default_layout`).

    Raises
    ------
    ScenarioError
        When the scenario names sensors the layout does not have.
    """

    def __init__(self, scenario: Scenario, layout: Layout | None = None):
        self.scenario = scenario
        self.layout = layout = layout or default_layout()
        ids = {s.id for s in layout.sensors}
        for field in ("dead_sensors", "stuck_sensors"):
            for i, sid in enumerate(getattr(scenario.faults, field)):
                if sid not in ids:
                    raise ScenarioError(f"scenario: faults.{field}.{i}: layout of site "
                                        f"{layout.site!r} has no sensor {sid!r}")
        xs = [s.x_m for s in layout.sensors]
        foot_x = [s.x_m for s in layout.sensors if s.mount == "foot"] or xs
        self.geometry = ArrayGeometry(min(xs), max(xs), float(np.mean(foot_x)),
                                      tuple(layout.sleepers_x_m))
        self.dynamics = impulse_responses(tuple(layout.sleepers_x_m))
        self._passages: list[TrainPassage] | None = None
        self._groups = []
        for gi, group in enumerate(layout.groups):
            if abs(group.rate_hz - round(group.rate_hz)) > 1e-9:
                raise ScenarioError(f"layout: groups.{gi}.rate_hz: the simulator needs a whole "
                                    f"number of Hz, got {group.rate_hz}")
            sensors = layout.sensors_in(group.name)
            readout = Readout(scenario.seed, gi, group.rate_hz,
                              np.array([s.lambda0_nm for s in sensors]),
                              np.array([s.k_pm_per_ue for s in sensors]),
                              [s.id for s in sensors], scenario.readout, scenario.faults)
            rails = np.array([0 if s.rail == "north" else 1 for s in sensors])
            table = influence_table(layout, sensors)
            per_rail = tuple(InfluenceTable(table.x0_m, table.dx_m, table.ue_per_kn[rails == r])
                             for r in (0, 1))
            self._groups.append(_Group(group.name, gi, float(group.rate_hz),
                                       [s.id for s in sensors], rails,
                                       np.array([s.x_m for s in sensors]),
                                       np.array([s.mount == "foot" for s in sensors]),
                                       np.array([np.sign(s.angle_deg) if s.mount == "web_rosette"
                                                 else 0.0 for s in sensors]), table,
                                       per_rail, readout))

    # -- schedule ------------------------------------------------------------------------------
    def _side_rail(self, direction: str) -> dict[str, int]:
        return {side: 0 if self.layout.side_rail(side, direction) == "north" else 1
                for side in ("left", "right")}

    def passages(self) -> Iterator[TrainPassage]:
        """Trains in time order (endless scenarios: forever, generated from the seed)."""
        sc = self.scenario
        if sc.endless:
            specs = fleet_trains(sc.seed, sc.endless) if sc.endless.fleet else endless_trains(sc.seed, sc.endless)
        else:
            specs = iter(sc.trains)
        t_free = sc.quiet_before_s
        for index, spec in enumerate(specs):
            passage = TrainPassage(spec, index, t_free + spec.gap_before_s, self.geometry,
                                   self._side_rail(spec.direction), sc.physics, self.dynamics)
            self._mark_seen(passage)
            t_free = passage.t_exit_s
            yield passage

    def _mark_seen(self, train: TrainPassage) -> None:
        """Fill each flat hit's ``seen_by``: gratings whose strain change exceeds 3 sigma."""
        threshold_pm = 3 * max(self.scenario.readout.noise_pm, QUANTUM_PM)
        kappa = self.scenario.physics.opposite_wheel_fraction
        for ev in train.events:
            seen = []
            t_event = ev.force.t0_s + IMPULSE_DT_S * np.arange(len(ev.force.delta_force_n))
            for group in self._groups:
                share = np.where(group.rails == train.rail_of_side[ev.side], 1.0, kappa)
                g = group.influence.at(train.axle_x_m(t_event)[ev.axle])
                change_ue = g * ev.force.delta_force_n[None] * 1e-3
                change_ue += self._dynamic_strain(group, ev)
                peak_pm = np.abs(change_ue).max(1) * share * group.readout.k_pm_per_ue
                seen += [sid for sid, p in zip(group.sensor_ids, peak_pm) if p > threshold_pm]
            ev.hit.seen_by = seen

    def end_time_s(self) -> float | None:
        """End of a finite scenario, s (None when endless)."""
        if self.scenario.endless:
            return None
        last = self.scenario.quiet_before_s
        for p in self._finite_passages():
            last = max(last, p.t_exit_s, p.t_truth_s)
        return last + self.scenario.quiet_after_s

    def _finite_passages(self) -> list[TrainPassage]:
        if self._passages is None:
            self._passages = list(self.passages())
        return self._passages

    # -- strain --------------------------------------------------------------------------------
    def _strain(self, group: _Group, first: int, count: int, trains: list[TrainPassage]) -> np.ndarray:
        """Sample-averaged strain (microstrain), shape (count, n_sensors)."""
        rate = group.rate_hz
        n_sub = max(1, int(np.ceil(self.scenario.readout.integration_rate_hz / rate - 1e-9)))
        offsets = (np.arange(n_sub) + 0.5) / n_sub - 0.5
        t = ((first + np.arange(count))[:, None] + offsets[None]).ravel() / rate
        strain = np.zeros((group.rails.size, t.size))
        inf = group.influence
        reach_lo, reach_hi = inf.x0_m, inf.x0_m + inf.dx_m * (inf.ue_per_kn.shape[1] - 1)
        for train in trains:
            live = (t >= train.t_enter_s) & (t <= train.t_exit_s)
            if not live.any():
                continue
            tl = t[live]
            dist = train.distance_m(tl)
            x = train.axle_x_m(tl)  # (n_axles, n_t)
            near = ((x >= reach_lo) & (x <= reach_hi)).any(1)
            if not near.any():
                continue
            force = train.wheel_force_kn(tl, dist, near)
            x_near = x[near]
            for side in range(2):
                rail = train.rail_of_side[side]
                g = group.rail_influence[rail].at(x_near)  # (n_rail_sensors, n_near, n_t)
                strain[np.ix_(group.rails == rail, live)] += np.einsum("san,an->sn", g,
                                                                       force[:, side])
        strain = strain.reshape(-1, count, n_sub).mean(2).T
        self._add_impacts(group, first, count, trains, strain)
        return strain

    def _add_impacts(self, group: _Group, first: int, count: int, trains: list[TrainPassage],
                     strain: np.ndarray) -> None:
        """Add the strain of flat impact forces, averaged over each sample.

        Every grating gets the quasi-static part (force deviation times its influence line
        at the moving contact); foot gratings and web rosettes also get the dynamic part, the
        difference between the rail's dynamic and static response (curvature, shear force)
        to the force history.  Web verticals need none: their compression follows the
        contact force itself (the web's own resonances are far above the read-out band).
        """
        rate = group.rate_hz
        t_first, t_last = first / rate, (first + count - 1) / rate
        width = max(1, int(round(1 / (rate * IMPULSE_DT_S))))
        kappa = self.scenario.physics.opposite_wheel_fraction
        for train in trains:
            for ev in train.events:
                f = ev.force
                t_end = f.t0_s + IMPULSE_DT_S * (len(f.delta_force_n) - 1)
                if t_end < t_first or f.t0_s > t_last:
                    continue
                k = np.arange(max(first, int(np.ceil(f.t0_s * rate))),
                              min(first + count - 1, int(np.floor(t_end * rate))) + 1)
                if k.size == 0:
                    continue
                tk = k / rate
                own = group.rails == train.rail_of_side[ev.side]
                share = np.where(own, 1.0, kappa)
                # Each output sample averages its interval (box filter), then is read off
                # the event's time grid by linear interpolation.
                pos = (tk - f.t0_s) / IMPULSE_DT_S
                i0 = np.clip(pos.astype(np.intp), 0, len(f.delta_force_n) - 2)
                frac = pos - i0
                averaged = uniform_filter1d(f.delta_force_n, width, mode="nearest")
                dforce_kn = (averaged[i0] * (1 - frac) + averaged[i0 + 1] * frac) * 1e-3
                g = group.influence.at(train.axle_x_m(tk)[ev.axle])  # (n_sensors, n_k)
                strain[k - first] += (g * share[:, None] * dforce_kn[None]).T
                dynamic = uniform_filter1d(self._dynamic_strain(group, ev), width, axis=1,
                                           mode="nearest")
                sampled = dynamic[:, i0] * (1 - frac) + dynamic[:, i0 + 1] * frac
                strain[k - first] += (sampled * share[:, None]).T

    def _dynamic_strain(self, group: _Group, ev) -> np.ndarray:
        """Dynamic minus static strain (microstrain) of one hit's force history.

        Foot gratings: bending strain -y0 w''; web rosettes: +-gamma/2 with
        gamma = V S / (I b G), as in the static influence lines.  The force is held at the hit
        position (it moves < 0.1 m during the impulse).  Returns shape
        (n_sensors_of_group, n_event); zero for web verticals and for gratings more than
        CURVATURE_NODES elements from the hit.
        """
        dyn = self.dynamics
        force = ev.force.delta_force_n
        first_sleeper = self.layout.sleepers_x_m[0]
        bays = np.round((ev.x_m - first_sleeper - dyn.offsets_m[ev.bay_index]) / dyn.pitch_m)
        load_x = first_sleeper + dyn.offsets_m[ev.bay_index] + bays * dyn.pitch_m
        rel = np.round((group.x_m - load_x) / ELEMENT_M).astype(int)
        near = np.abs(rel) <= CURVATURE_NODES
        out = np.zeros((group.rails.size, len(force)))
        shear_to_gamma = RAIL.first_moment_m3 / (RAIL.second_moment_m4 * RAIL.web_thickness_m
                                                 * RAIL.shear_modulus_pa)
        for use, kernels, static, to_ue in (
                (group.is_foot & near, dyn.curvature, dyn.static_curvature,
                 np.full(group.rails.size, -RAIL.foot_lever_m * 1e6)),
                ((group.rosette_sign != 0) & near, dyn.shear, dyn.static_shear,
                 group.rosette_sign * shear_to_gamma / 2 * 1e6)):
            if not use.any():
                continue
            nodes = CURVATURE_NODES + rel[use]
            h, h_static = kernels[ev.bay_index, nodes], static[ev.bay_index, nodes]
            response = fftconvolve(force[None], h, axes=1)[:, :len(force)] * IMPULSE_DT_S \
                - h_static[:, None] * force[None]
            out[use] = to_ue[use, None] * response
        return out

    # -- stream --------------------------------------------------------------------------------
    def stream(self, block_s: float = 0.01,
               announce_lead_s: float | None = None) -> Iterator[SimBlock | PassageTruth | TrainApproach]:
        """Blocks of every group for consecutive time spans, and truth after each train.

        Parameters
        ----------
        block_s : float
            Duration of one span, s; must hold a whole number of samples of every group.
        announce_lead_s : float, optional
            Also yield a :class:`TrainApproach` for every train with a ``train_id``, this long
            before its leading axle reaches the array (or, when the train is scheduled later
            than that, as soon as it is scheduled: still before any of its frames).

        Yields
        ------
        SimBlock, PassageTruth or TrainApproach
            Per span: one block per group (layout order), fewer samples or none where
            frames were dropped; a train's truth right after the span in which it has left
            the array + 1 s; a train's approach before the first span at or after its
            announcement time.
        """
        per_block = {}
        for g in self._groups:
            n = block_s * g.rate_hz
            if block_s <= 0 or abs(n - round(n)) > 1e-6:
                raise ValueError(f"block_s={block_s} s is not a whole number of samples of "
                                 f"group {g.name!r} at {g.rate_hz} Hz")
            per_block[g.name] = int(round(n))
        end_s = self.end_time_s()
        n_spans = None if end_s is None else int(np.ceil(end_s / block_s - 1e-9))
        spans_per_chunk = max(1, int(round(COMPUTE_CHUNK_S / block_s)))
        trains = self.passages() if n_spans is None else iter(self._finite_passages())
        live: list[TrainPassage] = []
        awaiting_truth: list[TrainPassage] = []
        upcoming = next(trains, None)
        # Trains a describer knows (they have a train_id), in schedule order, not yet announced.
        unannounced = [] if announce_lead_s is None else [upcoming]
        span = 0
        while n_spans is None or span < n_spans:
            chunk = spans_per_chunk if n_spans is None else min(spans_per_chunk, n_spans - span)
            chunk_end_s = (span + chunk) * block_s
            while upcoming is not None and upcoming.t_enter_s <= chunk_end_s:
                live.append(upcoming)
                awaiting_truth.append(upcoming)
                upcoming = next(trains, None)
                if announce_lead_s is not None:
                    unannounced.append(upcoming)
            unannounced = [t for t in unannounced if t is not None and t.spec.train_id is not None]
            live = [p for p in live if p.t_exit_s >= span * block_s]
            chunks = {}
            for g in self._groups:
                first = span * per_block[g.name]
                count = chunk * per_block[g.name]
                strain = self._strain(g, first, count, live)
                chunks[g.name] = g.readout.wavelengths(first, strain)
            for j in range(chunk):
                while unannounced and (approach := self._approach(unannounced[0], announce_lead_s,
                                                                  (span + j) * block_s)):
                    unannounced.pop(0)
                    yield approach
                for g in self._groups:
                    n = per_block[g.name]
                    first = (span + j) * n
                    yield from self._blocks(g, first, chunks[g.name][j * n:(j + 1) * n])
                span_end = (span + j + 1) * block_s
                for p in [p for p in awaiting_truth if p.t_truth_s <= span_end]:
                    awaiting_truth.remove(p)
                    yield p.truth
            span += chunk

    @staticmethod
    def _approach(train: TrainPassage, lead_s: float, t_s: float) -> TrainApproach | None:
        """The approach notice of an identified ``train`` if it is due at ``t_s``."""
        t_expected = train.t_enter_s + float(train.motion.time_at_distance(APPROACH_M))
        if t_s < t_expected - lead_s:
            return None
        return TrainApproach(train.index, t_s, t_expected, train.spec.train_facts())

    def _blocks(self, group: _Group, first: int, values: np.ndarray) -> Iterator[SimBlock]:
        """Cut dropped frames out of a block; add clock jitter to each piece's time stamp."""
        faults = self.scenario.faults
        if not (faults.dropped_batches_per_min or faults.clock_jitter_s):
            yield SimBlock(group.name, first, first / group.rate_hz, values)
            return
        keep = np.ones(len(values), dtype=bool)
        if faults.dropped_batches_per_min:
            keep = ~self._dropped((first + np.arange(len(values))) / group.rate_hz)
        runs = np.flatnonzero(np.diff(np.concatenate([[0], keep.astype(int), [0]])))
        for start, stop in zip(runs[::2], runs[1::2]):
            index = first + int(start)
            t0 = index / group.rate_hz
            if faults.clock_jitter_s:
                rng = np.random.default_rng([self.scenario.seed, group.index, index, 0x717])
                t0 += float(rng.normal(0, faults.clock_jitter_s))
            yield SimBlock(group.name, index, t0, values[start:stop])

    def _dropped(self, t_s: np.ndarray) -> np.ndarray:
        """Which times fall into a dropped batch of frames (same for every group)."""
        f = self.scenario.faults
        dropped = np.zeros(t_s.shape, dtype=bool)
        for sec in range(int(np.floor(t_s.min())) - 1, int(np.floor(t_s.max())) + 1):
            rng = np.random.default_rng([self.scenario.seed, max(sec, 0), 0xD7])
            starts = sec + rng.random(rng.poisson(f.dropped_batches_per_min / 60))
            for s0 in starts if sec >= 0 else []:
                dropped |= (t_s >= s0) & (t_s < s0 + f.dropped_batch_s)
        return dropped
