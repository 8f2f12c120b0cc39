"""The stacked passes of the flat detector give every wheel and grating exactly what it gets alone."""

import dataclasses
import math

import numpy as np
import pytest

import pipeline.flat.detector as detector
from pipeline.flat import FlatParams, detect_flats
from pipeline.flat.detector import judge_wheel, judge_wheels, unusable_gratings
from pipeline.flat.normalise import normalised_strains
from pipeline.flat.proximity import outlier_mask, outlier_masks
from pipeline.flat.wheel import prepare_wheel, prepare_wheels

from tests.pipeline.test_flat_detector import FLAT_AT_40, _passages, south_gratings_lost


@pytest.fixture(scope="module")
def passage_and_windows(layout):
    (passage, windows), = _passages(layout, FLAT_AT_40)[0]
    # Half the wheels with most south gratings lost: exclusions and empty wheels in the same batch.
    return passage, windows[::2] + south_gratings_lost(layout, windows[1::2])


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return a.shape == b.shape and np.array_equal(a, b, equal_nan=True)
    if dataclasses.is_dataclass(a):
        return all(_same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def test_wheels_prepared_together_equal_one_at_a_time(layout, passage_and_windows):
    passage, windows = passage_and_windows
    unusable = unusable_gratings(layout, passage.sensor_health)
    params = FlatParams()
    together = prepare_wheels(layout, windows, unusable, params)
    alone = [prepare_wheel(layout, w, unusable, params) for w in windows]
    assert [w.key for w in together] == [(w.header.axle_index, w.header.side) for w in windows]
    assert any(len(w.grating_ids) < 3 for w in alone) and any(len(w.grating_ids) > 15 for w in alone)
    for a, b in zip(together, alone):
        assert _same(a, b), a.key


@pytest.mark.parametrize("stacked_samples", [detector._STACKED_SAMPLES, 5_000])
def test_wheels_judged_together_equal_one_at_a_time(layout, passage_and_windows, monkeypatch, stacked_samples):
    passage, windows = passage_and_windows
    params = FlatParams()
    _, state = detect_flats(layout, passage, windows, params, None)
    wheels = prepare_wheels(layout, windows, unusable_gratings(layout, passage.sensor_health), params)
    # Without an ideal response the round-wheel kink stays in: many hits to compare.
    ys = normalised_strains(wheels, {}, params.own_zone_m)
    monkeypatch.setattr(detector, "_STACKED_SAMPLES", stacked_samples)  # 5000: one wheel per chunk
    together = judge_wheels(wheels, ys, state.posteriors, params)
    alone = [judge_wheel(w, y, state.posteriors, params) for w, y in zip(wheels, ys)]
    assert sum(len(j.hits) for j in alone) >= 3
    for a, b in zip(together, alone):
        assert _same(a, b), a.wheel.key


def test_outliers_of_all_gratings_together_equal_each_alone():
    rng = np.random.default_rng(5)
    groups = []
    for n_sets in (2, 5, 5, 8, 3):
        sets = [rng.normal(size=int(rng.integers(20, 60))) for _ in range(n_sets)]
        sets[-1] = sets[-1] * 6.0  # a wide dataset: an outlier in every group that can have one
        groups.append(sets)
    together = outlier_masks(groups, 0.6)
    alone = [outlier_mask(sets, 0.6) for sets in groups]
    assert sum(mask.sum() for mask in alone) >= 3
    for a, b in zip(together, alone):
        assert np.array_equal(a, b)


def test_wheel_with_every_grating_unusable_is_prepared_empty_and_says_why(layout, passage_and_windows):
    _, windows = passage_and_windows
    window = windows[0]
    on_rail = [s.id for s in layout.sensors if s.rail == window.header.rail and s.mount == "foot"]
    wheel = prepare_wheel(layout, window, {g: "marked faulty in the layout" for g in on_rail}, FlatParams())
    assert wheel.grating_ids == () and wheel.residual_ue.shape[1] == 0
    assert wheel.excluded == {g: "marked faulty in the layout" for g in on_rail}
