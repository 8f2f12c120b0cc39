"""A wheel whose window header misplaces it is reported as insufficient data, never a crash or a guess."""

import pytest

from pipeline.flat import FlatParams, detect_flats
from schemas.messages import WheelWindow

from tests.pipeline.test_flat_wrong_verdicts import _one_passage

SPEED_KMH = 40.0


@pytest.fixture(scope="module")
def passage_and_windows(layout):
    return _one_passage(layout, {"consist": "emu8", "vehicles": 1, "speed_kmh": SPEED_KMH, "gap_before_s": 0.5},
                        seed=5)


def test_a_wheel_whose_header_puts_every_crossing_outside_the_search_is_insufficient_data(layout,
                                                                                        passage_and_windows):
    """Seen on an empty freight wagon at 10.7 km/h: the last axle's header 5 % slow and its
    crossings 4-9 cm late, no crossing peak within the search on any grating; the detector raised
    IndexError and the whole passage was lost."""
    passage, windows = passage_and_windows
    speed_mps = SPEED_KMH / 3.6
    misplaced = [WheelWindow(w.header.model_copy(update={"t_center_s": w.header.t_center_s - 0.2 / speed_mps,
                                                          "speed_kmh": 0.95 * SPEED_KMH}), w.strain_ue)
                 if w.header.axle_index == 2 else w for w in windows]

    results, _ = detect_flats(layout, passage, misplaced, FlatParams(), None)

    for side in ("left", "right"):
        flat = results[(2, side)].flat
        assert flat.status == "insufficient_data" and not flat.detected
        assert "crossing peak found on 0 gratings" in flat.reason
        assert results[(2, side)].static_load_kN is None
    judged = [key for key, r in results.items() if r.flat.status == "judged"]
    assert sorted(judged) == sorted(key for key in results if key[0] != 2)
    assert not any(results[key].flat.detected for key in judged)
