"""One train's passage over the array: kinematics, wheel forces, flat hits and truth."""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np

from interrogator_sim.kinematics import Motion
from interrogator_sim.scenario import PhysicsSpec, TrainSpec, flat_length_mm
from interrogator_sim.track import ImpulseResponses
from interrogator_sim.wheel_rail import (HEALTHY_LOW_ORDERS, FlatStrike, ImpactForce,
                                         PolygonForceModel, flat_impacts, healthy_low_orders,
                                         polygon_amplitude_um)
from schemas.truth import AxleTruth, FlatHit, FlatTruth, PassageTruth, PolygonTruth, WheelTruth

APPROACH_M = 6.5  # a wheel this far outside the array no longer strains it
HIT_REACH_M = 3.0  # flat hits farther than this outside the array are not simulated
MIN_IMPACT_SPEED_MPS = 1.0  # below this a flat rolls over quasi-statically, no impact
TRUTH_DELAY_S = 1.0
SIDES = ("left", "right")
# A polygon harmonic above the healthy low orders (1-3: eccentricity and ovality, 10-20 dB on
# healthy wheels) at or above this level makes the wheel defective in the truth.
POLYGON_DEFECT_DB = 15.0
POLYGON_DEFECT_MIN_ORDER = max(HEALTHY_LOW_ORDERS) + 1


@dataclass(frozen=True)
class ArrayGeometry:
    """Where the array is: extent of all gratings and the middle of the foot gratings, m."""

    x_lo_m: float
    x_hi_m: float
    x_mid_m: float
    sleepers_x_m: tuple[float, ...]


@dataclass(frozen=True)
class FlatEvent:
    """A flat hit: force deviation on one wheel (a share of it reaches the other wheel).

    Attributes
    ----------
    axle, side : int
        Wheel (0-based axle, 0 left / 1 right).
    x_m : float
        Rail position of the hit, m.
    bay_index : int
        Index of the impulse-response bay offset nearest to the hit.
    force : ImpactForce
    hit : FlatHit
        Its entry in the truth (the simulator fills in ``seen_by``).
    """

    axle: int
    side: int
    x_m: float
    bay_index: int
    force: ImpactForce
    hit: FlatHit


class TrainPassage:
    """A scheduled train.

    Parameters
    ----------
    spec : TrainSpec
    index : int
        Index of the train in the scenario.
    t_enter_s : float
        Time the leading axle is APPROACH_M before the array, s.
    geometry : ArrayGeometry
    side_rail : dict
        ``{"left": rail_index, "right": rail_index}`` for this direction (0 north, 1 south).
    physics : PhysicsSpec
    dynamics : ImpulseResponses
    """

    def __init__(self, spec: TrainSpec, index: int, t_enter_s: float, geometry: ArrayGeometry,
                 side_rail: dict[str, int], physics: PhysicsSpec, dynamics: ImpulseResponses):
        self.spec, self.index, self.t_enter_s = spec, index, t_enter_s
        self.geometry = geometry
        consist = spec.consist_data()
        self.consist = consist
        self.offsets_m = consist.axle_offsets_m()
        n_axles = len(self.offsets_m)
        wheels = {(a, s): spec.wheels.get(f"{a + 1}/{SIDES[s]}")
                  for a in range(n_axles) for s in range(2)}
        # Per wheel (axle, side): static load (kN) and rolling radius (m), from the consist
        # unless the scenario gives the wheel its own.
        self.loads_kn = np.repeat(consist.wheel_loads_kN()[:, None], 2, axis=1)
        self.radius_m = np.full((n_axles, 2), consist.wheel_diameter_m / 2)
        for (a, s), w in wheels.items():
            if w is not None and w.static_load_kN is not None:
                self.loads_kn[a, s] = w.static_load_kN
            if w is not None and w.diameter_m is not None:
                self.radius_m[a, s] = w.diameter_m / 2
        self.unsprung_kg = physics.unsprung_mass_kg or consist.unsprung_mass_kg
        self.sign = 1.0 if spec.direction == "+x" else -1.0
        self.rail_of_side = np.array([side_rail["left"], side_rail["right"]])
        profile = spec.speed_profile or [(0.0, spec.speed_kmh)]
        self.motion = Motion(list(profile))
        self.x_entry_m = (geometry.x_lo_m - APPROACH_M if self.sign > 0
                          else geometry.x_hi_m + APPROACH_M)
        span = geometry.x_hi_m - geometry.x_lo_m
        last = self.offsets_m[-1]
        self.t_leave_s = t_enter_s + float(self.motion.time_at_distance(APPROACH_M + span + last))
        self.t_exit_s = t_enter_s + float(self.motion.time_at_distance(2 * APPROACH_M + span + last))
        self.t_truth_s = self.t_leave_s + TRUTH_DELAY_S
        self.s_mid_m = self.sign * (geometry.x_mid_m - self.x_entry_m) + self.offsets_m

        # Per wheel: its tread's harmonics (order, dB re 1 um, phase deg): the scenario's
        # polygon, or else the low-order out-of-roundness of a healthy wheel, drawn from the
        # train's identity so the same train brings the same wheels.
        identity = spec.train_id if spec.train_id is not None else f"{index}:{spec.consist}"
        tread_rng = np.random.default_rng([zlib.crc32(identity.encode()), 0x7EAD])
        self.treads = {key: ([(p.order, p.level_db, p.phase_deg) for p in w.polygon]
                             if w is not None and w.polygon else healthy_low_orders(tread_rng))
                       for key, w in wheels.items()}
        # Per wheel: orders, amplitudes (m), phases (rad) and its force model (shared between
        # wheels of equal load).
        self.polygons = {}
        models: dict[float, PolygonForceModel] = {}
        for (a, s), harmonics in self.treads.items():
            load = float(self.loads_kn[a, s])
            if load not in models:
                models[load] = PolygonForceModel(dynamics.receptance_freq_hz, dynamics.receptance,
                                                 self.unsprung_kg, load * 1e3)
            orders, levels, phases = np.array(harmonics, dtype=float).T
            self.polygons[(a, s)] = (orders, 1e-6 * np.array([polygon_amplitude_um(v) for v in levels]),
                                     np.radians(phases), models[load])
        self.events: list[FlatEvent] = []
        self.truth = self._build_truth(wheels, physics, dynamics)

    # -- kinematics ------------------------------------------------------------------------
    def distance_m(self, t_s: np.ndarray) -> np.ndarray:
        return self.motion.distance_m(np.asarray(t_s) - self.t_enter_s)

    def axle_x_m(self, t_s: np.ndarray) -> np.ndarray:
        """Axle positions, m, shape (n_axles,) + t_s.shape."""
        s = self.distance_m(t_s)
        return self.x_entry_m + self.sign * (s[None] - self.offsets_m.reshape(-1, *[1] * s.ndim))

    def wheel_force_kn(self, t_s: np.ndarray, distance_m: np.ndarray,
                       axles: np.ndarray | None = None) -> np.ndarray:
        """Static load plus polygon force, kN.

        Parameters
        ----------
        t_s, distance_m : ndarray, shape (n_t,)
            Times and the train's travelled distance at those times.
        axles : ndarray of bool, shape (n_axles,), optional
            Only these axles (default: all).

        Returns
        -------
        ndarray, shape (n_selected_axles, 2, n_t)
        """
        chosen = np.arange(len(self.offsets_m)) if axles is None else np.flatnonzero(axles)
        force = np.repeat(self.loads_kn[chosen, :, None], len(t_s), axis=2)
        chosen_set = set(chosen.tolist())
        wanted = [(a, s) for (a, s) in self.polygons if a in chosen_set]
        if not wanted:
            return force
        speed = self.motion.speed_mps(t_s - self.t_enter_s)
        row = {a: i for i, a in enumerate(chosen.tolist())}
        for a, s in wanted:
            orders, amp_m, phase, model = self.polygons[(a, s)]
            radius = self.radius_m[a, s]
            theta = (distance_m - self.s_mid_m[a]) / radius
            # At constant speed H is one value per order; otherwise it follows the speed.
            speeds = speed[:1] if np.ptp(speed) == 0 else speed
            h_re, h_im = model.force_per_m(orders[:, None] * speeds[None] / (2 * np.pi * radius))
            coeff = amp_m[:, None] * (h_re + 1j * h_im) * np.exp(1j * phase)[:, None]
            # exp(i n theta) for n = 1..max order by repeated multiplication (cheaper than trig).
            rotor = np.exp(1j * theta)
            powers = np.empty((int(orders.max()), len(theta)), dtype=complex)
            powers[0] = rotor
            for n in range(1, len(powers)):
                powers[n] = powers[n - 1] * rotor
            force[row[a], s] += (coeff * powers[orders.astype(int) - 1]).real.sum(0) * 1e-3
        return force

    # -- truth and flat hits -----------------------------------------------------------------
    def _build_truth(self, wheels, physics: PhysicsSpec, dynamics: ImpulseResponses) -> PassageTruth:
        t_mid = self.t_enter_s + self.motion.time_at_distance(self.s_mid_m)
        v_mid = self.motion.speed_mps(t_mid - self.t_enter_s)
        rail_names = ("north", "south")
        # Every flat hit of the train near the array, simulated in one batch.
        planned = {(a, s, i): self._plan_hits(a, s, flat, dynamics)
                   for (a, s), spec in wheels.items() for i, flat in enumerate(spec.flats if spec else [])}
        strikes = [strike for plan in planned.values() for _, _, strike in plan]
        impacts = iter(flat_impacts(strikes, physics.flat_gain))
        axles = []
        for a in range(len(self.offsets_m)):
            wheel_truths = []
            for s in range(2):
                spec = wheels[(a, s)]
                flats = [self._flat_truth(a, s, flat, planned[(a, s, i)], impacts)
                         for i, flat in enumerate(spec.flats if spec else [])]
                polygon = [PolygonTruth(order=n, level_db=level, phase_deg=phase)
                           for n, level, phase in self.treads[(a, s)]]
                defective = bool(flats) or any(p.level_db >= POLYGON_DEFECT_DB
                                               and p.order >= POLYGON_DEFECT_MIN_ORDER for p in polygon)
                wheel_truths.append(WheelTruth(
                    side=SIDES[s], rail=rail_names[self.rail_of_side[s]],
                    static_load_kN=float(self.loads_kn[a, s]), diameter_m=2 * float(self.radius_m[a, s]),
                    flats=flats, polygon=polygon, defective=defective))
            axles.append(AxleTruth(index=a + 1, t_s=float(t_mid[a]),
                                   speed_kmh=float(v_mid[a] * 3.6), wheels=wheel_truths))
        return PassageTruth(train_index=self.index, consist=self.spec.consist,
                            train_id=self.spec.train_id, direction=self.spec.direction,
                            t_first_axle_s=float(t_mid[0]), t_last_axle_s=float(t_mid[-1]),
                            axles=axles)

    def _plan_hits(self, a: int, s: int, flat, dynamics: ImpulseResponses
                   ) -> list[tuple[float, int, FlatStrike]]:
        """The hits of one flat near the array: (rail position m, bay index, strike)."""
        g = self.geometry
        radius = float(self.radius_m[a, s])
        circumference = 2 * np.pi * radius
        length_m = flat_length_mm(flat.depth_mm, flat.kind, 2 * radius) / 1000
        first_arc = flat.position_deg / 360 * circumference
        # Hit k is at travelled distance s_mid + first_arc + k C; keep those near the array.
        s_lo = self.sign * (g.x_lo_m - HIT_REACH_M - self.x_entry_m) if self.sign > 0 else \
            self.sign * (g.x_hi_m + HIT_REACH_M - self.x_entry_m)
        s_hi = s_lo + (g.x_hi_m - g.x_lo_m) + 2 * HIT_REACH_M
        base = self.s_mid_m[a] + first_arc
        ks = np.arange(math.ceil((s_lo + self.offsets_m[a] - base) / circumference),
                       math.floor((s_hi + self.offsets_m[a] - base) / circumference) + 1)
        plan = []
        for k in ks:
            s_hit = base + k * circumference
            t_hit = self.t_enter_s + float(self.motion.time_at_distance(s_hit))
            v = float(self.motion.speed_mps(t_hit - self.t_enter_s))
            if v < MIN_IMPACT_SPEED_MPS:
                continue
            x_hit = float(self.x_entry_m + self.sign * (s_hit - self.offsets_m[a]))
            bay = dynamics.nearest(x_hit, g.sleepers_x_m[0])
            plan.append((x_hit, bay, FlatStrike(t_hit, v, float(self.loads_kn[a, s]) * 1e3,
                                                self.unsprung_kg, radius, flat.kind,
                                                flat.depth_mm / 1000, length_m, dynamics.point[bay])))
        return plan

    def _flat_truth(self, a: int, s: int, flat, plan: list[tuple[float, int, FlatStrike]],
                    impacts) -> FlatTruth:
        """Truth of one flat; records its hits' events, taking their forces from ``impacts``."""
        hits = []
        for x_hit, bay, strike in plan:
            force = next(impacts)
            hit = FlatHit(t_s=strike.t_hit_s, x_m=x_hit, peak_force_kN=force.peak_force_n / 1e3,
                          min_force_kN=force.min_force_n / 1e3, contact_loss=force.contact_loss)
            self.events.append(FlatEvent(a, s, x_hit, bay, force, hit))
            hits.append(hit)
        length_mm = flat_length_mm(flat.depth_mm, flat.kind, 2 * float(self.radius_m[a, s]))
        return FlatTruth(kind=flat.kind, depth_mm=flat.depth_mm, length_mm=length_mm,
                         depth_relation="L^2/(8R)" if flat.kind == "fresh" else "L^2/(16R)",
                         position_deg=flat.position_deg, hits=hits)
