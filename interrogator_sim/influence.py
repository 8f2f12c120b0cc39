"""Strain of every grating per kN of wheel load, as a function of the load position.

Each mount type has its own strain model on top of the rail's static section forces:

* ``foot``: bending strain M y0 / EI (tension positive under a sagging moment);
* ``web_rosette``: the +-45 deg gauges see eps_z / 2 +- gamma / 2, gamma = V S / (I b G), so
  the shear part flips sign as the load passes the section (V = sum of upward forces on the
  -x side: negative while the load is on the -x side, so the +45 deg gauge is then
  compressed); eps_z is the web's local vertical compression under a load near the section;
* ``web_vertical``: web compression eps_z at the grating, a narrow negative bell
  -P phi(x - x_s) / (E b h), phi(u) = 1 / (1 + (u/a)^2)^2.

The two web faces differ by lateral bending of the web: the contact band on the railhead
sits off the web's centre line, so the load bends the web sideways and the faces see
eps_z (1 +- r) (gauge face +, field face -), r = ``RailParams.web_face_bending_ratio``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from interrogator_sim.track import RAIL, RailParams, static_response
from schemas.layout import Layout

INFLUENCE_REACH_M = 6.0  # beyond this the rail response is < 1e-3 of its peak


@dataclass(frozen=True)
class InfluenceTable:
    """Strain per kN of load on a uniform grid of load positions.

    Attributes
    ----------
    x0_m, dx_m : float
        First grid position and step, m.
    ue_per_kn : ndarray, shape (n_sensors, n_pos)
        Rows in the order of the sensors given to :func:`influence_table`.
    """

    x0_m: float
    dx_m: float
    ue_per_kn: np.ndarray

    def at(self, x_m: np.ndarray) -> np.ndarray:
        """Interpolate at load positions ``x_m`` (any shape); zero outside the grid.

        Returns
        -------
        ndarray, shape (n_sensors,) + x_m.shape
        """
        pos = (np.asarray(x_m) - self.x0_m) / self.dx_m
        n_pos = self.ue_per_kn.shape[1]
        inside = (pos >= 0) & (pos < n_pos - 1)
        pos = np.where(inside, pos, 0.0)
        i0 = pos.astype(np.intp)
        frac = pos - i0
        table = self.ue_per_kn
        return (table[:, i0] * (1 - frac) + table[:, i0 + 1] * frac) * inside


FACE_SIGN = {"gauge": 1.0, "field": -1.0}


def sensor_strain_per_kn(sensor, load_x_m: np.ndarray, section_forces, rail: RailParams = RAIL):
    """Strain (microstrain per kN) of one grating for loads at ``load_x_m``."""
    if sensor.mount == "foot":
        return section_forces.moment(sensor.x_m) * rail.foot_lever_m / rail.bending_stiffness * 1e9
    bell = 1 / (1 + ((load_x_m - sensor.x_m) / rail.web_vertical_spread_m) ** 2) ** 2
    compression = -bell / (rail.youngs_modulus_pa * rail.web_thickness_m
                           * rail.web_vertical_height_m) * 1e9
    on_face = compression * (1 + FACE_SIGN[sensor.face] * rail.web_face_bending_ratio)
    if sensor.mount == "web_rosette":
        gamma = section_forces.shear(sensor.x_m) * rail.first_moment_m3 / (
            rail.second_moment_m4 * rail.web_thickness_m * rail.shear_modulus_pa)
        return on_face / 2 + np.sign(sensor.angle_deg) * gamma / 2 * 1e9
    return on_face


def influence_table(layout: Layout, sensors: list, rail: RailParams = RAIL) -> InfluenceTable:
    """Influence lines of ``sensors`` for the layout's sleepers (FE solved once, cached)."""
    xs = [s.x_m for s in layout.sensors]
    lo, hi = min(xs) - INFLUENCE_REACH_M, max(xs) + INFLUENCE_REACH_M
    forces = static_response(tuple(layout.sleepers_x_m), round(lo, 6), round(hi, 6), rail)
    rows = [sensor_strain_per_kn(s, forces.load_x_m, forces, rail) for s in sensors]
    x = forces.load_x_m
    return InfluenceTable(float(x[0]), float(x[1] - x[0]), np.asarray(rows))
