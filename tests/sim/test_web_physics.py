"""Web gratings: dynamic shear of impacts, and the two web faces."""

from __future__ import annotations

import numpy as np
import pytest

from interrogator_sim.influence import influence_table
from interrogator_sim.track import CURVATURE_NODES, IMPULSE_DT_S, RAIL, impulse_responses
from tests.sim.helpers import QUIET_READOUT, one_car, run, scenario_dict


def test_shear_impulse_responses_integrate_to_the_static_shear(layout):
    """int V(t) dt of a unit impulse equals the static shear of a unit force (0.15-0.5 m away)."""
    dynamics = impulse_responses(tuple(layout.sleepers_x_m))
    nodes = CURVATURE_NODES + np.array([-10, -3, 3, 10])
    integral = dynamics.shear[:, nodes].sum(2) * IMPULSE_DT_S
    assert integral == pytest.approx(dynamics.static_shear[:, nodes], rel=0.02, abs=1e-3)


def test_field_and_gauge_faces_differ_by_the_web_bending(layout):
    sensors = layout.sensors_in("web")
    lines = dict(zip([s.id for s in sensors], influence_table(layout, sensors).ue_per_kn))
    r = RAIL.web_face_bending_ratio
    # Vertical gratings above the same sleeper: gauge face (1 + r), field face (1 - r).
    assert lines["NWV2"].min() / lines["NWV1"].min() == pytest.approx((1 + r) / (1 - r))
    # Rosettes: the shear (+45 minus -45) is the same on both faces, their sum is not.
    field_shear, gauge_shear = lines["NWO1"] - lines["NWO2"], lines["NWO3"] - lines["NWO4"]
    assert np.allclose(field_shear, gauge_shear)
    field_sum, gauge_sum = lines["NWO1"] + lines["NWO2"], lines["NWO3"] + lines["NWO4"]
    assert gauge_sum.min() / field_sum.min() == pytest.approx((1 + r) / (1 - r))


def test_web_rosettes_carry_the_dynamic_shear_of_an_impact(layout):
    """A fresh 0.3 mm flat striking at the rosette section x = 1.65 m at 40 km/h: the shear
    read by the rosettes differs from the quasi-static shear of the force change (rail
    inertia), and the truth lists the rosettes that see the hit."""
    flat = {"1/left": {"flats": [{"depth_mm": 0.3, "kind": "fresh", "position_deg": 18.8}]}}
    healthy, _, _ = run(scenario_dict([one_car(40)], readout=QUIET_READOUT))
    flawed, truths, sim = run(scenario_dict([one_car(40, flat)], readout=QUIET_READOUT))
    hit = next(h for h in truths[0].axles[0].wheels[0].flats[0].hits if 1.55 < h.x_m < 1.75)
    ids = [s.id for s in layout.sensors_in("web")]
    assert {"NWO5", "NWO6", "NWO7", "NWO8"} <= set(hit.seen_by)
    train = next(sim.passages())
    event = next(e for e in train.events if e.hit.t_s == hit.t_s)
    group = next(g for g in sim._groups if g.name == "web")
    dynamic = sim._dynamic_strain(group, event)
    shear_rows = [ids.index(i) for i in ("NWO5", "NWO6")]
    assert np.abs(dynamic[shear_rows]).max() > 5.0  # microstrain beyond the quasi-static shear
    assert np.allclose(dynamic[shear_rows[0]], -dynamic[shear_rows[1]])
    assert not dynamic[[ids.index(i) for i in ("NWV1", "NWV3")]].any()
