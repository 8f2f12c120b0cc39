"""Train consists as data: axle positions, wheel loads, wheel size and unsprung mass.

A consist is a vehicle type repeated ``vehicles`` times.  Axle positions are metres
behind the front of the vehicle; the values follow the thesis (EMU: 2.5 m wheelbase,
18 m bogie centres) and common freight/metro dimensions where the thesis is silent.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class VehicleType:
    """One vehicle of a consist.

    Attributes
    ----------
    length_m : float
        Coupler-to-coupler length, m.
    axle_positions_m : tuple of float
        Axle positions behind the vehicle front, m, front axle first.
    wheel_load_kN : float
        Static load of each wheel, kN.
    """

    length_m: float
    axle_positions_m: tuple[float, ...]
    wheel_load_kN: float


@dataclass(frozen=True)
class Consist:
    """A train type.

    Attributes
    ----------
    name : str
        Scenario name of the consist.
    vehicles : tuple of VehicleType
        The vehicles of the full-length train, front first.
    wheel_diameter_m : float
        Nominal rolling diameter of every wheel, m.
    unsprung_mass_kg : float
        Unsprung mass per wheel (half a wheelset plus its share of axle boxes), kg.
    """

    name: str
    vehicles: tuple[VehicleType, ...]
    wheel_diameter_m: float
    unsprung_mass_kg: float

    @property
    def axles_per_vehicle(self) -> int:
        return len(self.vehicles[0].axle_positions_m)

    def truncated(self, n_vehicles: int) -> Consist:
        """The first ``n_vehicles`` vehicles (repeating the pattern when more are asked)."""
        pattern = self.vehicles
        chosen = tuple(pattern[i % len(pattern)] for i in range(n_vehicles))
        return Consist(self.name, chosen, self.wheel_diameter_m, self.unsprung_mass_kg)

    def axle_offsets_m(self) -> np.ndarray:
        """Distance of every axle behind the leading axle, m, shape (n_axles,)."""
        offsets = []
        front = 0.0
        for vehicle in self.vehicles:
            offsets.extend(front + p for p in vehicle.axle_positions_m)
            front += vehicle.length_m
        offsets_arr = np.asarray(offsets)
        return offsets_arr - offsets_arr[0]

    def wheel_loads_kN(self) -> np.ndarray:
        """Static wheel load of every axle, kN, shape (n_axles,)."""
        return np.concatenate([np.full(len(v.axle_positions_m), v.wheel_load_kN)
                               for v in self.vehicles])


def _bogie_vehicle(length_m: float, bogie_centres_m: float, wheelbase_m: float,
                   wheel_load_kN: float) -> VehicleType:
    mid = length_m / 2
    half_c, half_w = bogie_centres_m / 2, wheelbase_m / 2
    axles = (mid - half_c - half_w, mid - half_c + half_w, mid + half_c - half_w,
             mid + half_c + half_w)
    return VehicleType(length_m, tuple(round(a, 4) for a in axles), wheel_load_kN)


# EMU: thesis Ch. 4 geometry, car length 25 m assumed; end cars at the thesis's 63.8 kN,
# powered middle cars heavier (up to the 80 kN of the Ch. 4 vehicle).
_EMU_END = _bogie_vehicle(25.0, 18.0, 2.5, 63.8)
_EMU_MOTOR = _bogie_vehicle(25.0, 18.0, 2.5, 72.0)
_EMU_TRAILER = _bogie_vehicle(25.0, 18.0, 2.5, 68.0)
_METRO_END = _bogie_vehicle(22.0, 15.7, 2.5, 70.0)
_METRO_MID = _bogie_vehicle(22.0, 15.7, 2.5, 75.0)
_WAGON_EMPTY = _bogie_vehicle(12.5, 8.2, 1.83, 25.0)
_WAGON_LOADED = _bogie_vehicle(12.5, 8.2, 1.83, 120.0)

CONSISTS: dict[str, Consist] = {
    "emu8": Consist("emu8", (_EMU_END, _EMU_MOTOR, _EMU_TRAILER, _EMU_MOTOR, _EMU_MOTOR,
                             _EMU_TRAILER, _EMU_MOTOR, _EMU_END), 0.92, 700.0),
    "metro6": Consist("metro6", (_METRO_END, _METRO_MID, _METRO_MID, _METRO_MID, _METRO_MID,
                                 _METRO_END), 0.84, 650.0),
    "freight4_empty": Consist("freight4_empty", (_WAGON_EMPTY,) * 20, 0.84, 600.0),
    "freight4_loaded": Consist("freight4_loaded", (_WAGON_LOADED,) * 20, 0.84, 600.0),
}
