"""Fixtures of the simulator tests."""

from __future__ import annotations

import pytest

from schemas.layout import default_layout


@pytest.fixture(scope="session")
def layout():
    return default_layout()
