"""A window prepares to the same wheel whatever the memory order of its strain.

The segmenter hands windows over Fortran-ordered (each grating's column contiguous), a
decoded message is C-ordered, and a caller may pass a strided view: the flat detector
reads the window's memory directly (segments, neighbour load profile), so each layout
must give every number bit for bit.
"""

import numpy as np
import pytest

from pipeline.flat import FlatParams
from pipeline.flat.detector import unusable_gratings
from pipeline.flat.wheel import prepare_wheels
from schemas.messages import WheelWindow

from tests.pipeline.test_flat_detector import FLAT_AT_40, _passages
from tests.pipeline.test_flat_stacked import _same


def _strided(strain: np.ndarray) -> np.ndarray:
    """The same values as a view with a column step of two elements (neither C nor Fortran order)."""
    doubled = np.repeat(strain, 2, axis=1)
    return doubled[:, ::2]


@pytest.fixture(scope="module")
def passage_and_windows(layout):
    (passage, windows), = _passages(layout, FLAT_AT_40)[0]
    return passage, windows


@pytest.mark.parametrize("layout_of", [np.ascontiguousarray, np.asfortranarray, _strided],
                         ids=["C", "Fortran", "strided"])
def test_every_memory_order_prepares_the_same_wheels(layout, passage_and_windows, layout_of):
    passage, windows = passage_and_windows
    unusable = unusable_gratings(layout, passage.sensor_health)
    params = FlatParams()
    reordered = [WheelWindow(header=w.header, strain_ue={g: layout_of(a) for g, a in w.strain_ue.items()})
                 for w in windows]
    foot = reordered[0].strain_ue["foot"]
    assert foot.flags.c_contiguous == (layout_of is np.ascontiguousarray)
    assert foot.flags.f_contiguous == (layout_of is np.asfortranarray)
    expected = prepare_wheels(layout, windows, unusable, params)
    got = prepare_wheels(layout, reordered, unusable, params)
    # Neighbours found on some wheels (a bogie mate), so the profile's reading is compared too.
    assert any(w.static_load_kN != w.seen_load_kN for w in expected)
    for a, b in zip(expected, got):
        assert _same(a, b), a.key
