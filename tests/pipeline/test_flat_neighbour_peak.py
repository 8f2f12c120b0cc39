"""The neighbour correction reads the top of a neighbour's peak in the load profile, wherever it lies.

Under a point load the rail's moment has a kink, so the profile's peak is a tent: read 2 cm
off its top it is 0.7 % of the wheel's load lower (EMU bogie mate, bench/flat_throughput.py
inputs).  The profile is read coarsely first and finely near the coarse maximum; a peak
between two coarse distances must still be read at its top.
"""

import numpy as np
import pytest

from pipeline.flat import FlatParams
from pipeline.flat.wheel import NEIGHBOUR_COARSE_STEPS, NEIGHBOUR_STEP_M, _Plan, neighbour_loads_kN

RATE_HZ, SPEED_MPS = 1000.0, 10.0  # 100 rows per metre: the 2 cm grid falls on whole rows
FRAMES, GRATINGS, OWN_KN, PEAK_UE_PER_KN = 800, 5, 100.0, 2.0
TENT_HALF_WIDTH_M = 0.7


def _plan_with_neighbour(distance_m: float, height_kN: float) -> tuple[_Plan, np.ndarray]:
    """A window whose gratings read the wheel's own load at u = 0 and a tent of ``height_kN`` at u = distance_m."""
    crossing_rows = 350 + 3 * np.arange(GRATINGS)
    u_m = (np.arange(FRAMES)[:, None] - crossing_rows[None, :]) / (RATE_HZ / SPEED_MPS)
    profile_kN = height_kN * np.maximum(0.0, 1.0 - np.abs(u_m - distance_m) / TENT_HALF_WIDTH_M)
    profile_kN[np.abs(u_m) < 0.005] = OWN_KN
    plan = _Plan(window=None, strain=np.asfortranarray(profile_kN * PEAK_UE_PER_KN), t0_s=0.0, frame_count=FRAMES,
                 rate_hz=RATE_HZ, direction=1.0, speed0_mps=SPEED_MPS, x_mid_m=0.0, columns=np.arange(GRATINGS),
                 column_ids=tuple(f"F{j}" for j in range(GRATINGS)), x_g=np.zeros(GRATINGS),
                 excluded={}, passes=1, zone=0, pad=0, length=0)
    return plan, crossing_rows / RATE_HZ


@pytest.mark.parametrize("distance_m", [1.86, 2.5, -2.14], ids=["between coarse", "on coarse", "ahead"])
def test_the_neighbours_share_is_read_at_the_top_of_its_peak(distance_m):
    assert round((abs(distance_m) - 1.2) / NEIGHBOUR_STEP_M) % NEIGHBOUR_COARSE_STEPS or distance_m == 2.5
    params = FlatParams()
    table = np.array(params.neighbour_influence_ratio)
    plan, t_cross_s = _plan_with_neighbour(distance_m, height_kN=80.0)
    got = neighbour_loads_kN([plan], np.arange(GRATINGS), t_cross_s, np.array([SPEED_MPS]),
                             np.full(GRATINGS, PEAK_UE_PER_KN), [GRATINGS], np.array([OWN_KN]), params)
    ratio = np.interp(abs(distance_m), table[:, 0], table[:, 1])
    np.testing.assert_allclose(got, [ratio * (80.0 - ratio * OWN_KN)], rtol=1e-12)


def test_a_profile_below_a_tenth_of_the_wheels_load_is_no_neighbour():
    plan, t_cross_s = _plan_with_neighbour(1.86, height_kN=0.09 * OWN_KN)
    got = neighbour_loads_kN([plan], np.arange(GRATINGS), t_cross_s, np.array([SPEED_MPS]),
                             np.full(GRATINGS, PEAK_UE_PER_KN), [GRATINGS], np.array([OWN_KN]), FlatParams())
    assert got.tolist() == [0.0]
