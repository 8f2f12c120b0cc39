"""Simulator -> segmentation -> windows, in-process, for the polygon bench scripts.

The same code path as the live services: the simulated interrogator's blocks are fed to the
streaming :class:`pipeline.segmentation.Segmenter`, whose wheel windows and passage records
go to the polygon detector; the simulator's ground truth is paired with each passage.
"""

from __future__ import annotations

from dataclasses import dataclass

from interrogator_sim import SimBlock, Simulator
from interrogator_sim.scenario import Scenario
from pipeline.segmentation import Segmenter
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
    segmenter = Segmenter(layout)
    passages: list[SimulatedPassage] = []
    truths: list[PassageTruth] = []
    pending: list[WheelWindow] = []

    def take(events) -> None:
        for event in events:
            if isinstance(event, WheelWindow):
                pending.append(event)
            elif isinstance(event, PassageRecord):
                mine = [w for w in pending if w.header.passage_id == event.passage_id]
                pending[:] = [w for w in pending if w.header.passage_id != event.passage_id]
                passages.append(SimulatedPassage(event, mine, None))

    for item in Simulator(scenario, layout).stream():
        if isinstance(item, SimBlock):
            take(segmenter.feed(item.group, item.first_sample_index, item.t0_s, item.wavelengths_nm))
        else:
            truths.append(item)
    take(segmenter.flush())
    for p in passages:
        # Pair by time: the truth whose axles fall inside the passage.
        p.truth = next((t for t in truths if p.passage.t_start_s <= t.t_first_axle_s <= p.passage.t_end_s),
                       None)
    return passages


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
