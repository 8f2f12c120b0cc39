"""A learned ideal's curve is the same array and the same state whether a passage made it or a file held it."""

import numpy as np
import pytest

from pipeline.flat.state import LearnedIdeal


def test_a_curve_made_by_a_passage_equals_the_same_curve_loaded():
    curve = np.array([np.nan, 0.125, -2.5, np.nan])
    made, other = LearnedIdeal.of_curves([12.0, 12.0], np.array([curve, [np.nan, 0.125, -2.0, np.nan]]))
    loaded = LearnedIdeal.model_validate(made.model_dump(mode="json"))
    assert made.ue_per_kN == [None, 0.125, -2.5, None]
    np.testing.assert_array_equal(loaded.curve(), curve)
    np.testing.assert_array_equal(made.curve(), curve)
    assert made == loaded and loaded == made  # both with their arrays converted
    assert other.ue_per_kN == [None, 0.125, -2.0, None]
    assert made != other


def test_a_stored_curve_cannot_be_changed_through_its_array():
    curves = np.array([[0.5, 1.0]])
    ideal, = LearnedIdeal.of_curves([1.0], curves)
    curves[0, 0] = 9.0  # the caller's array is not the state's
    assert ideal.curve()[0] == 0.5
    with pytest.raises(ValueError, match="read-only"):
        ideal.curve()[1] = 0.0
