"""Rail on discrete spring-damper supports: static influence lines and point receptance.

A small Euler-Bernoulli finite-element model (Hermite beam elements, pads as springs and
dashpots at the sleepers) is solved once per layout and cached:

* static: for a unit load at every position of a 5 mm grid, the support reactions, from
  which the bending moment and shear force at any section follow exactly by equilibrium;
* dynamic: the impulse response of the rail at every 5 cm of one sleeper bay (Newmark time
  stepping): displacement under the load (the track's driving-point receptance in time),
  and curvature and shear force around it (the dynamic part of the foot and web-shear
  strain of an impact).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla


@dataclass(frozen=True)
class RailParams:
    """UIC60/CHN60 rail and pad constants (thesis Ch. 3, seed notes §1.4).

    Attributes
    ----------
    youngs_modulus_pa, second_moment_m4, mass_per_length_kg_m : float
        E (Pa), I (m^4), rho*A (kg/m).
    pad_stiffness_n_m, pad_damping_ns_m : float
        Pad (fastener) stiffness (N/m) and damping (N s/m) per support.
    foot_lever_m : float
        Distance from the neutral axis down to the foot gratings, m.
    shear_modulus_pa : float
        G of rail steel, Pa.
    web_thickness_m, first_moment_m3 : float
        Web thickness b at the neutral axis (m) and first moment S of the head above it (m^3).
    web_vertical_height_m, web_vertical_spread_m : float
        Effective height (m) over which the web carries a wheel load in compression, and the
        half-width (m) of the compression bell above the support.
    web_face_bending_ratio : float
        Lateral bending strain of the web on each face per unit of its local vertical
        compression (field and gauge faces read eps_z (1 -+ r)).  An assumption: the contact
        band sits a few mm off the web's centre line and the head's torsional stiffness
        spreads the moment, so the faces differ by some tens of per cent of the local
        compression, not by the ~6 e / b of a bare web plate.
    rail_loss_factor, loss_reference_hz : float
        Loss factor of the rail steel (thesis Ch. 4 track set: eta_r = 0.01) and the frequency
        (Hz) at which the stiffness-proportional damping that models it equals it.
    """

    youngs_modulus_pa: float = 206e9
    second_moment_m4: float = 3.217e-5
    mass_per_length_kg_m: float = 60.8
    pad_stiffness_n_m: float = 6.0e7
    pad_damping_ns_m: float = 3.625e4
    foot_lever_m: float = 0.075
    shear_modulus_pa: float = 7.7e10
    web_thickness_m: float = 0.0165
    first_moment_m3: float = 2.3e-4
    web_vertical_height_m: float = 0.1
    web_vertical_spread_m: float = 0.08
    web_face_bending_ratio: float = 0.1
    rail_loss_factor: float = 0.01
    loss_reference_hz: float = 1000.0

    @property
    def bending_stiffness(self) -> float:
        return self.youngs_modulus_pa * self.second_moment_m4


RAIL = RailParams()
ELEMENT_M = 0.05
GRID_STEP_M = 0.005
MODEL_HALF_LENGTH_M = 20.0
IMPULSE_DT_S = 2e-5
IMPULSE_DURATION_S = 0.02
RECEPTANCE_MAX_HZ = 3000.0  # polygon order 40 at 350 km/h is ~1.3 kHz


def _support_positions(sleepers_x_m: tuple[float, ...], lo: float, hi: float) -> np.ndarray:
    """The layout's sleepers, continued with the end pitches to cover [lo, hi], m."""
    s = np.asarray(sleepers_x_m)
    left_pitch, right_pitch = s[1] - s[0], s[-1] - s[-2]
    before = s[0] - left_pitch * np.arange(int((s[0] - lo) / left_pitch), 0, -1)
    after = s[-1] + right_pitch * np.arange(1, int((hi - s[-1]) / right_pitch) + 1)
    return np.concatenate([before, s, after])


@dataclass(frozen=True)
class RailModel:
    """Assembled FE model.

    Attributes
    ----------
    nodes_m : ndarray, shape (n_nodes,)
        Node positions, m.
    support_nodes : ndarray of int, shape (n_supports,)
        Node index of every support.
    stiffness, mass, damping : scipy.sparse.csc_matrix, shape (2 n_nodes, 2 n_nodes)
        DOFs are (w, w') per node, w positive downward.  The damping holds the pad dashpots
        and the rail's own loss (stiffness-proportional on the bending stiffness).
    """

    nodes_m: np.ndarray
    support_nodes: np.ndarray
    stiffness: sp.csc_matrix
    mass: sp.csc_matrix
    damping: sp.csc_matrix

    def load_vectors(self, x_m: np.ndarray) -> sp.csc_matrix:
        """Consistent nodal loads of a unit point force at each position, shape (n_dof, n)."""
        nodes = self.nodes_m
        elem = np.clip(np.searchsorted(nodes, x_m, side="right") - 1, 0, len(nodes) - 2)
        length = nodes[elem + 1] - nodes[elem]
        xi = (x_m - nodes[elem]) / length
        shapes = np.stack([1 - 3 * xi**2 + 2 * xi**3, length * (xi - 2 * xi**2 + xi**3),
                           3 * xi**2 - 2 * xi**3, length * (-xi**2 + xi**3)])
        rows = np.stack([2 * elem, 2 * elem + 1, 2 * elem + 2, 2 * elem + 3])
        cols = np.broadcast_to(np.arange(len(x_m)), rows.shape)
        return sp.csc_matrix((shapes.ravel(), (rows.ravel(), cols.ravel())),
                             shape=(2 * len(nodes), len(x_m)))


def build_rail_model(sleepers_x_m: tuple[float, ...], centre_m: float,
                     rail: RailParams = RAIL) -> RailModel:
    """Assemble the rail over ``centre_m`` +- MODEL_HALF_LENGTH_M with free ends."""
    lo, hi = centre_m - MODEL_HALF_LENGTH_M, centre_m + MODEL_HALF_LENGTH_M
    supports = _support_positions(sleepers_x_m, lo, hi)
    grid = np.arange(lo, hi + ELEMENT_M / 2, ELEMENT_M)
    nodes = np.unique(np.round(np.concatenate([grid, supports]), 9))
    n_dof = 2 * len(nodes)
    lengths = np.diff(nodes)
    ei, rho_a = rail.bending_stiffness, rail.mass_per_length_kg_m
    rows, cols, k_vals, m_vals = [], [], [], []
    for e, length in enumerate(lengths):
        dofs = np.arange(2 * e, 2 * e + 4)
        l1, l2, l3 = length, length**2, length**3
        ke = ei / l3 * np.array([[12, 6 * l1, -12, 6 * l1], [6 * l1, 4 * l2, -6 * l1, 2 * l2],
                                 [-12, -6 * l1, 12, -6 * l1], [6 * l1, 2 * l2, -6 * l1, 4 * l2]])
        me = rho_a * l1 / 420 * np.array([[156, 22 * l1, 54, -13 * l1],
                                         [22 * l1, 4 * l2, 13 * l1, -3 * l2],
                                         [54, 13 * l1, 156, -22 * l1],
                                         [-13 * l1, -3 * l2, -22 * l1, 4 * l2]])
        rows.append(np.repeat(dofs, 4))
        cols.append(np.tile(dofs, 4))
        k_vals.append(ke.ravel())
        m_vals.append(me.ravel())
    rows_a, cols_a = np.concatenate(rows), np.concatenate(cols)
    support_nodes = np.searchsorted(nodes, np.round(supports, 9))
    pad_dofs = 2 * support_nodes
    k_pad = sp.csc_matrix((np.full(len(pad_dofs), rail.pad_stiffness_n_m), (pad_dofs, pad_dofs)),
                          shape=(n_dof, n_dof))
    c_pad = sp.csc_matrix((np.full(len(pad_dofs), rail.pad_damping_ns_m), (pad_dofs, pad_dofs)),
                          shape=(n_dof, n_dof))
    stiffness = sp.csc_matrix((np.concatenate(k_vals), (rows_a, cols_a)), shape=(n_dof, n_dof))
    mass = sp.csc_matrix((np.concatenate(m_vals), (rows_a, cols_a)), shape=(n_dof, n_dof))
    # Rail loss as damping proportional to the bending stiffness: loss factor eta_r at the
    # reference frequency, rising with frequency.  Without it the mesh's highest bending
    # modes (~24 kHz for 5 cm elements, where Euler-Bernoulli is no longer valid anyway)
    # are undamped: the pads barely move in them and Newmark average acceleration keeps
    # their energy, so every impact left a curvature ringing of ~4 % of its peak 20 ms later.
    rail_damping = rail.rail_loss_factor / (2 * np.pi * rail.loss_reference_hz) * stiffness
    return RailModel(nodes, support_nodes, (stiffness + k_pad).tocsc(), mass,
                     (c_pad + rail_damping).tocsc())


@dataclass(frozen=True)
class StaticResponse:
    """Section forces per unit load on a load-position grid.

    Attributes
    ----------
    load_x_m : ndarray, shape (n_pos,)
        Uniform grid of load positions, m.
    support_x_m : ndarray, shape (n_supports,)
    reactions : ndarray, shape (n_supports, n_pos)
        Upward support reactions per newton of downward load.
    """

    load_x_m: np.ndarray
    support_x_m: np.ndarray
    reactions: np.ndarray

    def moment(self, section_x_m: float) -> np.ndarray:
        """Sagging bending moment at a section per newton of load, N m/N, shape (n_pos,)."""
        left = self.support_x_m < section_x_m
        from_supports = (self.reactions[left] * (section_x_m - self.support_x_m[left, None])).sum(0)
        return from_supports - np.clip(section_x_m - self.load_x_m, 0, None)

    def shear(self, section_x_m: float) -> np.ndarray:
        """Shear force (upward forces left of the section) per newton of load, shape (n_pos,)."""
        left = self.support_x_m < section_x_m
        return self.reactions[left].sum(0) - (self.load_x_m < section_x_m)


@lru_cache(maxsize=8)
def static_response(sleepers_x_m: tuple[float, ...], lo_m: float, hi_m: float,
                    rail: RailParams = RAIL) -> StaticResponse:
    """Unit-load response for load positions on [lo_m, hi_m] at GRID_STEP_M (cached)."""
    model = build_rail_model(sleepers_x_m, (lo_m + hi_m) / 2, rail)
    load_x = lo_m + GRID_STEP_M * np.arange(int(round((hi_m - lo_m) / GRID_STEP_M)) + 1)
    # Maxwell reciprocity: the deflection at support k under a load at x equals the
    # deflection at x under a unit load at support k, so one solve per support suffices.
    n_dof = model.stiffness.shape[0]
    unit_at_supports = np.zeros((n_dof, len(model.support_nodes)))
    unit_at_supports[2 * model.support_nodes, np.arange(len(model.support_nodes))] = 1.0
    lines = spla.splu(model.stiffness).solve(unit_at_supports)
    reactions = rail.pad_stiffness_n_m * (model.load_vectors(load_x).T @ lines).T
    return StaticResponse(load_x, model.nodes_m[model.support_nodes], reactions)


@dataclass(frozen=True)
class ImpulseResponses:
    """Rail response to a unit force impulse at bay offsets (one sleeper bay, periodic).

    Attributes
    ----------
    offsets_m : ndarray, shape (n_q,)
        Load positions after a sleeper, m (a grid of ELEMENT_M over one bay).
    pitch_m : float
        Sleeper pitch, m.
    point : ndarray, shape (n_q, n_steps)
        Rail displacement under the load, m/(N s), at IMPULSE_DT_S from t = 0.
    curvature : ndarray, shape (n_q, 2 * CURVATURE_NODES + 1, n_steps)
        Rail curvature w'' (1/m per N s) at nodes -CURVATURE_NODES..+CURVATURE_NODES
        ELEMENT_M apart around the load.
    static_curvature : ndarray, shape (n_q, 2 * CURVATURE_NODES + 1)
        The same for a static unit force, 1/m per N, from the same mesh.
    shear, static_shear : ndarray, shapes as ``curvature`` and ``static_curvature``
        Shear force V = -EI w''' at the same nodes (upward forces on the -x side of the
        section, the sign of :meth:`StaticResponse.shear`): N per N s, and N per N.
    receptance_freq_hz, receptance : ndarray, shape (n_f,)
        Bay-averaged driving-point receptance (complex, m/N) on a 1 Hz grid.
    """

    offsets_m: np.ndarray
    pitch_m: float
    point: np.ndarray
    curvature: np.ndarray
    static_curvature: np.ndarray
    shear: np.ndarray
    static_shear: np.ndarray
    receptance_freq_hz: np.ndarray
    receptance: np.ndarray

    def nearest(self, x_m: float, first_sleeper_m: float) -> int:
        """Index of the tabulated bay offset nearest to a load at ``x_m``."""
        offset = (x_m - first_sleeper_m) % self.pitch_m
        distance = np.abs(self.offsets_m - offset)
        return int(np.argmin(np.minimum(distance, self.pitch_m - distance)))


CURVATURE_NODES = 60  # +-3 m at ELEMENT_M: the impact strain beyond is below the noise


def _nodal_derivative_matrix(nodes: np.ndarray, order: int) -> sp.csr_matrix:
    """Sparse map from DOFs (w, w') to w'' (order 2) or w''' (order 3) at every node,
    averaging the two elements that meet there."""
    n = len(nodes)
    lengths = np.diff(nodes)
    rows, cols, vals = [], [], []
    for e, length in enumerate(lengths):
        dofs = [2 * e, 2 * e + 1, 2 * e + 2, 2 * e + 3]
        if order == 2:
            at_start = np.array([-6, -4 * length, 6, -2 * length]) / length**2  # w'' at xi = 0
            at_end = np.array([6, 2 * length, -6, 4 * length]) / length**2      # w'' at xi = 1
        else:  # w''' is constant along a cubic Hermite element
            at_start = at_end = np.array([12, 6 * length, -12, 6 * length]) / length**3
        for node, coeff in ((e, at_start), (e + 1, at_end)):
            weight = 0.5 if 0 < node < n - 1 else 1.0
            rows.extend([node] * 4)
            cols.extend(dofs)
            vals.extend(weight * coeff)
    return sp.csr_matrix((vals, (rows, cols)), shape=(n, 2 * n))


@lru_cache(maxsize=8)
def impulse_responses(sleepers_x_m: tuple[float, ...], rail: RailParams = RAIL) -> ImpulseResponses:
    """Impulse responses for loads at every ELEMENT_M of one bay (cached).

    Newmark average-acceleration integration of the FE model; the impulse is applied as an
    initial velocity M^-1 f.  The supports are taken as periodic with the layout's median
    pitch, so one bay describes them all.
    """
    x0 = sleepers_x_m[0]
    pitch = float(np.median(np.diff(sleepers_x_m)))
    offsets = ELEMENT_M * np.arange(int(round(pitch / ELEMENT_M)))
    model = build_rail_model(sleepers_x_m, x0, rail)
    f = model.load_vectors(x0 + offsets).toarray()
    load_nodes = np.searchsorted(model.nodes_m, np.round(x0 + offsets, 9))
    around = load_nodes[:, None] + np.arange(-CURVATURE_NODES, CURVATURE_NODES + 1)[None]
    curv = _nodal_derivative_matrix(model.nodes_m, 2)
    shear_of = -rail.bending_stiffness * _nodal_derivative_matrix(model.nodes_m, 3)
    cols = np.arange(len(offsets))[:, None]
    dt = IMPULSE_DT_S
    m, c, k = model.mass, model.damping, model.stiffness
    static = spla.splu(k).solve(f)
    static_curvature = (curv @ static)[around, cols]
    static_shear = (shear_of @ static)[around, cols]
    mass_lu = spla.splu(m)
    u = np.zeros_like(f)
    v = mass_lu.solve(f)
    a = mass_lu.solve(-(c @ v))
    k_eff = spla.splu((k + 2 / dt * c + 4 / dt**2 * m).tocsc())
    n_steps = int(round(IMPULSE_DURATION_S / dt))
    point = np.zeros((len(offsets), n_steps))
    curvature = np.zeros((len(offsets), around.shape[1], n_steps))
    shear = np.zeros_like(curvature)
    for n in range(1, n_steps):
        rhs = m @ (4 / dt**2 * u + 4 / dt * v + a) + c @ (2 / dt * u + v)
        u_new = k_eff.solve(rhs)
        v_new = 2 / dt * (u_new - u) - v
        a = 4 / dt**2 * (u_new - u) - 4 / dt * v - a
        u, v = u_new, v_new
        point[:, n] = np.einsum("ij,ij->j", f, u)
        curvature[:, :, n] = (curv @ u)[around, cols]
        shear[:, :, n] = (shear_of @ u)[around, cols]
    freq = np.arange(0.0, RECEPTANCE_MAX_HZ + 1.0)
    return ImpulseResponses(offsets, pitch, point, curvature, static_curvature, shear, static_shear, freq,
                            receptance(point.mean(0), freq))


def receptance(impulse_response: np.ndarray, freq_hz: np.ndarray) -> np.ndarray:
    """Driving-point receptance alpha(f) = integral g(t) exp(-i 2 pi f t) dt, m/N.

    Parameters
    ----------
    impulse_response : ndarray, shape (n_steps,)
        g(t) sampled at IMPULSE_DT_S.
    freq_hz : ndarray, shape (n_f,)

    Returns
    -------
    ndarray of complex, shape (n_f,)
    """
    t = IMPULSE_DT_S * np.arange(impulse_response.shape[-1])
    return np.exp(-2j * np.pi * np.outer(freq_hz, t)) @ impulse_response * IMPULSE_DT_S
