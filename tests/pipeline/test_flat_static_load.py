"""The static wheel load reads the simulator's true wheel load, whatever the wheel's neighbours on the rail."""

import warnings

import numpy as np
import pytest

from pipeline.flat import FlatParams, detect_flats

from tests.pipeline.conftest import scenario, simulate
from tests.pipeline.test_flat_wrong_verdicts import _one_passage

TOLERANCE = 0.03


@pytest.mark.parametrize("train", [
    {"consist": "freight4_loaded", "vehicles": 2, "speed_kmh": 25, "gap_before_s": 0.5},  # bogie mates 1.83 m apart
    {"consist": "freight4_empty", "vehicles": 2, "speed_kmh": 70, "gap_before_s": 0.5},
    {"consist": "emu8", "vehicles": 1, "speed_kmh": 40, "gap_before_s": 0.5},  # 2.5 m apart
], ids=lambda train: f"{train['consist']}-{train['speed_kmh']}")
def test_static_load_of_healthy_wheels_is_within_3_percent_of_the_truth(layout, train):
    passage, windows = _one_passage(layout, train)
    _, truths = simulate(scenario([train], seed=11, faults={}))
    truth_kN = {(a.index, w.side): w.static_load_kN for a in truths[0].axles for w in a.wheels}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        results, _ = detect_flats(layout, passage, windows, FlatParams(), None)

    ratio = np.array([results[key].static_load_kN / truth_kN[key] for key in truth_kN])
    assert np.all(np.abs(ratio - 1.0) <= TOLERANCE), ratio


def test_a_configuration_recorded_before_the_neighbour_correction_keeps_its_loads():
    recorded = FlatParams().model_dump(mode="json")
    del recorded["neighbour_influence_ratio"]
    recorded["influence_peak_ue_per_kN"] = [[0.0, 1.721], [0.15, 1.995], [0.3, 2.095]]
    assert FlatParams.model_validate(recorded).neighbour_influence_ratio == []
    # a configuration recorded now round-trips with it
    assert FlatParams.model_validate(FlatParams().model_dump(mode="json")) == FlatParams()


def test_bad_neighbour_table_names_the_field():
    with pytest.raises(ValueError, match="neighbour_influence_ratio"):
        FlatParams(neighbour_influence_ratio=[(1.0, -0.2), (0.5, 0.05)])
    with pytest.raises(ValueError, match="neighbour_influence_ratio"):
        FlatParams(neighbour_influence_ratio=[(1.0, -1.5)])
