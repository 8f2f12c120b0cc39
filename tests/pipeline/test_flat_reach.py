"""The echo and ringing checks reach only as far as their parameters say, and the context covers them."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.flat import FlatParams, context_distance_m
from pipeline.flat.detector import Judged, mark_echoes, mark_ringing, ringing_turns
from pipeline.flat.opposite import HitSummary

SPEED_MPS = 10.0
DIAMETER_M = 0.92
HALF_ARRAY_M = 1.5


def _judged(key, t_mid_s, hit_times_s, peak_ue, rail="north"):
    wheel = SimpleNamespace(key=key, rail=rail, speed_mps=SPEED_MPS, t_mid_s=t_mid_s)
    summaries = [HitSummary(wheel=key, t_s=t, t_start_s=t - 0.002, t_stop_s=t + 0.002, peak_ue=peak_ue)
                 for t in hit_times_s]
    return Judged(wheel=wheel, gratings_used=[], hits=[None] * len(summaries), summaries=summaries,
                  peaks_by_grating=[{} for _ in summaries], limits={})


def _pair(spacing_m, target_hit_s, source_hit_s):
    """A strong hit of axle 1 left and a weaker one of axle 2 left, ``spacing_m`` behind it."""
    source, target = (1, "left"), (2, "left")
    judged = {source: _judged(source, 0.0, [source_hit_s], 20.0),
              target: _judged(target, spacing_m / SPEED_MPS, [target_hit_s], 8.0)}
    timing = {source: (0.0, SPEED_MPS), target: (spacing_m / SPEED_MPS, SPEED_MPS)}
    return judged, timing, target


@pytest.mark.parametrize("reach_m", [2.6, 4.0])
@pytest.mark.parametrize("step_m", [-0.05, 0.05])
def test_ringing_rejects_only_within_its_reach_and_the_context_holds_it(reach_m, step_m):
    params = FlatParams(ringing_reach_m=reach_m, echo_reach_m=2.0)
    circumference = np.pi * DIAMETER_M
    spacing_m = reach_m + step_m
    # The source's defect strikes one revolution after its observed hit, seen under the target.
    judged, timing, target = _pair(spacing_m, target_hit_s=circumference / SPEED_MPS, source_hit_s=0.0)
    mark_ringing(judged, {k: (circumference, circumference) for k in judged}, timing, HALF_ARRAY_M,
                 params, {target})
    rejected = 0 in judged[target].rejected
    assert rejected == (spacing_m <= reach_m)
    assert context_distance_m(params) >= reach_m


@pytest.mark.parametrize("step_m", [-0.05, 0.05])
def test_echo_rejects_only_within_its_reach_and_the_context_holds_it(step_m):
    params = FlatParams(echo_reach_m=2.5, ringing_reach_m=1.0)
    spacing_m = params.echo_reach_m + step_m
    judged, timing, target = _pair(spacing_m, target_hit_s=0.3, source_hit_s=0.3)
    mark_echoes(judged, timing, params, {target})
    assert (0 in judged[target].rejected) == (spacing_m <= params.echo_reach_m)
    assert context_distance_m(params) == params.echo_reach_m


def test_revolutions_that_can_ring_follow_from_the_reach():
    circumference = np.pi * 0.8  # the shortest unknown diameter
    # 2 (half array + own zone) = 3.9 m: two revolutions (5.03 m) need a reach of 0.98 m or more.
    assert ringing_turns(circumference, HALF_ARRAY_M, FlatParams(ringing_reach_m=0.9)) == 1
    assert ringing_turns(circumference, HALF_ARRAY_M, FlatParams(ringing_reach_m=2.6)) == 2
    assert ringing_turns(circumference, HALF_ARRAY_M, FlatParams(ringing_reach_m=4.0)) == 3


def test_a_strike_two_revolutions_out_rings_only_when_two_revolutions_can_reach():
    circumference = np.pi * DIAMETER_M
    spacing_m = 2.0 * circumference - 3.5  # the target sees the second strike at the array's far end
    for reach_m, rejected in ((0.5, False), (2.6, True)):
        params = FlatParams(ringing_reach_m=reach_m, echo_reach_m=0.5)
        assert ringing_turns(circumference, HALF_ARRAY_M, params) == (1 if not rejected else 2)
        judged, timing, target = _pair(min(spacing_m, reach_m), target_hit_s=2 * circumference / SPEED_MPS,
                                       source_hit_s=0.0)
        mark_ringing(judged, {k: (circumference, circumference) for k in judged}, timing, HALF_ARRAY_M,
                     params, {target})
        assert (0 in judged[target].rejected) == rejected
