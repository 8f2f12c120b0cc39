"""Helpers for the segmentation tests: simulate a scenario once, feed it in any chunking."""

from __future__ import annotations

import functools
import json

import numpy as np
import pytest

from interrogator_sim import SimBlock, Simulator, load_scenario
from schemas.layout import default_layout
from schemas.truth import PassageTruth

FAULTS = {"lost_peak_fraction": 0.01, "dead_sensors": ["NF05"]}


def scenario(trains: list[dict], seed: int = 11, faults: dict | None = None, **extra) -> dict:
    """A ``trackside.scenario/1`` dict with short quiet track around the trains."""
    return {"schema": "trackside.scenario/1", "seed": seed, "quiet_before_s": 1.0,
            "quiet_after_s": 1.0, "trains": trains,
            "faults": FAULTS if faults is None else faults, **extra}


@functools.lru_cache(maxsize=16)
def _simulate(scenario_json: str) -> tuple[tuple[SimBlock, ...], tuple[PassageTruth, ...]]:
    sim = Simulator(load_scenario(json.loads(scenario_json)), default_layout())
    blocks, truths = [], []
    for item in sim.stream(0.01):
        (blocks if isinstance(item, SimBlock) else truths).append(item)
    return tuple(blocks), tuple(truths)


def simulate(data: dict) -> tuple[tuple[SimBlock, ...], tuple[PassageTruth, ...]]:
    """Simulator blocks (10 ms, groups interleaved) and truths of a scenario, cached."""
    return _simulate(json.dumps(data, sort_keys=True))


def feed_blocks(seg, blocks) -> list:
    """Feed simulator blocks as they come, then flush; return all events."""
    events = []
    for b in blocks:
        events += seg.feed(b.group, b.first_sample_index, b.t0_s, b.wavelengths_nm)
    return events + seg.flush()


def rechunked(blocks, layout, frames: dict[str, int]) -> list[tuple[str, int, float, np.ndarray]]:
    """The same samples cut into chunks of ``frames[group]`` frames, interleaved in time.

    Only for streams without dropped frames (contiguous sample indices per group).
    """
    per_group: dict[str, list[SimBlock]] = {}
    for b in blocks:
        per_group.setdefault(b.group, []).append(b)
    chunks = []
    for group, bs in per_group.items():
        rate = layout.group(group).rate_hz
        first = bs[0].first_sample_index
        values = np.vstack([b.wavelengths_nm for b in bs])
        assert bs[-1].first_sample_index + len(bs[-1].wavelengths_nm) - first == len(values)
        n = frames[group]
        for lo in range(0, len(values), n):
            index = first + lo
            chunks.append((index / rate, group, index, index / rate, values[lo:lo + n]))
    chunks.sort(key=lambda c: (c[0], c[1]))
    return [c[1:] for c in chunks]


@pytest.fixture(scope="session")
def layout():
    return default_layout()
