"""Endless mode with a fleet: named trainsets that come back, so wheel histories build up.

A real line sees the same trainsets day after day; a train describer names each one as it
approaches.  Here train ``i`` is a trainset of the fleet drawn from (seed, i), at a drawn
speed and gap; its defective wheels keep their defects, which grow a little with every
passage of that trainset.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

from interrogator_sim.scenario import MAX_FLAT_DEPTH_MM, EndlessSpec, TrainSpec, WheelSpec

MAX_POLYGON_DB = 50.0  # the scenario's upper limit of a polygon level


def _grown(wheel: WheelSpec, factor: float) -> WheelSpec:
    """A wheel's defects scaled by ``factor`` (flat depth, polygon amplitude); lengths follow the depth."""
    flats = [f.model_copy(update={"depth_mm": round(min(f.depth_mm * factor, MAX_FLAT_DEPTH_MM), 4),
                                  "length_mm": None}) for f in wheel.flats]
    polygon = [p.model_copy(update={"level_db": round(min(p.level_db + 20 * math.log10(factor), MAX_POLYGON_DB), 2)})
               for p in wheel.polygon]
    return wheel.model_copy(update={"flats": flats, "polygon": polygon})


def fleet_trains(seed: int, spec: EndlessSpec) -> Iterator[TrainSpec]:
    """Passages of the fleet's trainsets for ever, determined by ``seed``.

    Parameters
    ----------
    seed : int
        Scenario seed.
    spec : EndlessSpec
        With ``fleet`` set; gaps and speeds are drawn from its ranges.

    Yields
    ------
    TrainSpec
        With the trainset's ``train_id``, ``vehicle_type``, direction and (grown) defects.
    """
    if not spec.fleet:
        raise ValueError("fleet_trains needs an endless spec with a fleet")
    fleet = spec.fleet
    defective = [i for i, t in enumerate(fleet) if t.defective]
    passes = [0] * len(fleet)
    index = 0
    while True:
        rng = np.random.default_rng([seed, index, 0xF1EE7])
        if index == 0 and spec.first_train_defective:
            chosen = defective[int(rng.integers(len(defective)))]
        else:
            chosen = int(rng.integers(len(fleet)))
        trainset = fleet[chosen]
        factor = (1.0 + spec.defect_growth_per_passage) ** passes[chosen]
        wheels = {key: _grown(w, factor) for key, w in trainset.wheels.items()}
        gap_s = round(float(rng.uniform(spec.gap_min_s, spec.gap_max_s)), 2)
        if index == 0 and spec.first_train_gap_s is not None:
            gap_s = spec.first_train_gap_s
        yield trainset.as_train(speed_kmh=round(float(rng.uniform(spec.speed_min_kmh, spec.speed_max_kmh)), 1),
                                gap_before_s=gap_s, wheels=wheels)
        passes[chosen] += 1
        index += 1
