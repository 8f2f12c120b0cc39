"""Simulator -> segmentation -> windows, in-process, for the polygon bench scripts.

The same code path as the live services: the simulated interrogator's blocks are fed to the
streaming :class:`pipeline.segmentation.Segmenter`, whose wheel windows and passage records
go to the polygon detector; the simulator's ground truth is paired with each passage.
"""

from __future__ import annotations

from dataclasses import dataclass

from harness import simulate_and_segment
from interrogator_sim.scenario import Scenario
from schemas.layout import Layout
from schemas.messages import PassageRecord, WheelWindow
from schemas.truth import PassageTruth


@dataclass
class SimulatedPassage:
    passage: PassageRecord
    windows: list[WheelWindow]
    truth: PassageTruth | None


def simulate(scenario: Scenario, layout: Layout) -> list[SimulatedPassage]:
    """Every passage of a finite scenario with its windows and truth, in time order."""
    segmented, truths = simulate_and_segment(layout, scenario)
    # Pair by time: the truth whose axles fall inside the passage.
    return [SimulatedPassage(p, windows, next((t for t in truths
                                                if p.t_start_s <= t.t_first_axle_s <= p.t_end_s), None))
            for p, windows in segmented]


POLYGON_DB = 15.0  # a harmonic at or above this level (order >= 4) makes a wheel polygonal
MIN_POLYGON_ORDER = 4  # orders 1-3 are eccentricity and ovality, part of healthy background


def truth_of(truth: PassageTruth) -> dict[tuple[int, str], list]:
    """(axle, side) -> the wheel's polygon harmonics (order >= 4, >= 15 dB), strongest first;
    empty for a healthy wheel (background roughness only)."""
    out = {}
    for a in truth.axles:
        for w in a.wheels:
            strong = [p for p in w.polygon if p.order >= MIN_POLYGON_ORDER and p.level_db >= POLYGON_DB]
            out[(a.index, w.side)] = sorted(strong, key=lambda p: -p.level_db)
    return out
