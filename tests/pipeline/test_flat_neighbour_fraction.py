"""A hit carried by one grating alone is not an impact (issue 5: two false flat alarms of
bench/flat_random.py seed 3, 4.3 ue on one grating against 0.3 and 0.6 ue on its neighbours).

An impact's strain falls to ~0.6 of its at-impact value 0.15 m away and the impact lies at
most half a pitch from its strongest grating, so the nearer adjacent grating carries a
sizeable share; the hit is rejected when neither does, unless a neighbour is unusable.

Measured (the larger adjacent grating's RMS over the impact / the strongest grating's):
real flats' hits >= 0.47 (bench/flat_random.py --trains 16 seeds 1-3: 0.47 once at 100 km/h,
otherwise >= 0.58; bench/flat_blind_test.py >= 0.64); the two false alarms of seed 3 0.14
and 0.20.  FlatParams.min_neighbour_fraction = 0.23 is half the smallest real share.
"""

import numpy as np
import pytest

from pipeline.flat import FlatParams, detect_flats
from pipeline.flat.detector import judge_wheel, unusable_gratings
from pipeline.flat.normalise import fuse_ideal_responses, normalised_strains
from pipeline.flat.wheel import prepare_wheels

from tests.pipeline.test_flat_detector import FLAT_AT_40, _passages

PULSE_SAMPLES = 21  # ~4 ms at 5 kHz: one impact at 40 km/h


@pytest.fixture(scope="module")
def healthy_wheel(layout):
    """A healthy north-rail wheel of the 40 km/h passage (NF05 dead), its strain and posteriors."""
    (passage, windows), = _passages(layout, FLAT_AT_40)[0]
    params = FlatParams()
    _, state = detect_flats(layout, passage, windows, params, None)
    wheels = [w for w in prepare_wheels(layout, windows, unusable_gratings(layout, passage.sensor_health), params)
              if w.rail == "north"]
    ideal = fuse_ideal_responses(wheels, params.own_zone_m, params.min_wheels_for_ideal)
    ys = normalised_strains(wheels, ideal, params.own_zone_m)
    index = next(i for i, w in enumerate(wheels) if w.key[0] == 1)
    return wheels[index], ys[index], state.posteriors


def _with_pulses(wheel, y, posteriors, centre: str, shares: dict[str, float]) -> np.ndarray:
    """``y`` plus a pulse on each grating in ``shares`` when the wheel is over ``centre``.

    The pulse peaks at share x 10 x the largest Chauvenet half-width of the wheel's gratings.
    """
    limits = judge_wheel(wheel, y, posteriors, FlatParams()).limits
    amplitude = 10 * max((high - low) / 2 for low, high in limits.values())
    ids = list(wheel.grating_ids)
    c = ids.index(centre)
    at_window = wheel.segment_start[c] + int(np.nanargmin(np.abs(wheel.u_m[:, c])))
    pulsed = y.copy()
    shape = np.hanning(PULSE_SAMPLES)
    for gid, share in shares.items():
        j = ids.index(gid)
        first = at_window - wheel.segment_start[j] - PULSE_SAMPLES // 2
        pulsed[first:first + PULSE_SAMPLES, j] += share * amplitude * shape
    return pulsed


def _verdicts(wheel, y, posteriors, params=FlatParams()) -> list[str | None]:
    """Each hit's rejection reason, None for a hit kept."""
    judged = judge_wheel(wheel, y, posteriors, params)
    return [judged.rejected.get(i) for i in range(len(judged.hits))]


def test_the_wheel_alone_has_no_hit(healthy_wheel):
    assert _verdicts(*healthy_wheel) == []


def test_a_hit_on_one_grating_alone_is_rejected_naming_its_neighbours(healthy_wheel):
    wheel, y, posteriors = healthy_wheel
    pulsed = _with_pulses(wheel, y, posteriors, "NF12", {"NF12": 1.0, "NF10": 0.5, "NF14": 0.5})
    reason, = _verdicts(wheel, pulsed, posteriors)
    assert "min_neighbour_fraction" in reason and "NF11, NF13" in reason
    # Without the rule the same hit is kept: the rule alone rejects it.
    assert _verdicts(wheel, pulsed, posteriors, FlatParams(min_neighbour_fraction=0.0)) == [None]


def test_an_impact_spread_over_the_rail_is_kept(healthy_wheel):
    wheel, y, posteriors = healthy_wheel
    pulsed = _with_pulses(wheel, y, posteriors, "NF12",
                          {"NF12": 1.0, "NF11": 0.6, "NF13": 0.6, "NF10": 0.4, "NF14": 0.4})
    assert _verdicts(wheel, pulsed, posteriors) == [None]


def test_a_dead_neighbour_never_rejects(healthy_wheel):
    wheel, y, posteriors = healthy_wheel
    assert "NF05" not in wheel.grating_ids  # dead in the scenario
    pulsed = _with_pulses(wheel, y, posteriors, "NF06", {"NF06": 1.0, "NF04": 0.5, "NF08": 0.5})
    assert _verdicts(wheel, pulsed, posteriors) == [None]


def test_the_fraction_is_validated():
    with pytest.raises(ValueError, match="min_neighbour_fraction"):
        FlatParams(min_neighbour_fraction=1.5)
