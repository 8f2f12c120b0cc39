"""Endless mode: an unending, seed-determined sequence of trains for the live demo."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from interrogator_sim.consists import CONSISTS
from interrogator_sim.scenario import EndlessSpec, TrainSpec

FREIGHT_WAGONS = (8, 24)  # shorter than a real freight train so the demo keeps moving


def endless_trains(seed: int, spec: EndlessSpec) -> Iterator[TrainSpec]:
    """Trains for ever: a mix of consists, speeds, directions and some defective wheels.

    Train ``i`` depends only on (seed, i), so a restarted demo repeats itself.
    """
    index = 0
    while True:
        rng = np.random.default_rng([seed, index, 0xE0])
        consist = spec.consists[int(rng.integers(len(spec.consists)))]
        vehicles = int(rng.integers(*FREIGHT_WAGONS)) if consist.startswith("freight") else None
        n_axles = len(CONSISTS[consist].truncated(vehicles).axle_offsets_m()) if vehicles \
            else len(CONSISTS[consist].axle_offsets_m())
        wheels: dict[str, dict] = {}
        defective = rng.random() < spec.defective_train_fraction
        if defective or (index == 0 and spec.first_train_defective):
            for _ in range(int(rng.integers(1, 3))):
                key = f"{int(rng.integers(1, n_axles + 1))}/{rng.choice(['left', 'right'])}"
                wheels.setdefault(key, {"flats": [], "polygon": []})
                if rng.random() < 0.7:
                    if not wheels[key]["flats"]:
                        wheels[key]["flats"].append({
                            "depth_mm": round(float(rng.uniform(0.1, 0.4)), 3),
                            "kind": str(rng.choice(["fresh", "rounded"])),
                            "position_deg": round(float(rng.uniform(0, 360)), 1) % 360})
                else:
                    wheels[key]["polygon"] = [{"order": int(rng.integers(15, 26)),
                                               "level_db": round(float(rng.uniform(18, 30)), 1),
                                               "phase_deg": round(float(rng.uniform(0, 360)), 1) % 360}]
        gap_s = round(float(rng.uniform(spec.gap_min_s, spec.gap_max_s)), 2)
        if index == 0 and spec.first_train_gap_s is not None:
            gap_s = spec.first_train_gap_s
        yield TrainSpec.model_validate({
            "consist": consist, "vehicles": vehicles,
            "speed_kmh": round(float(rng.uniform(spec.speed_min_kmh, spec.speed_max_kmh)), 1),
            "direction": str(rng.choice(["+x", "-x"])),
            "gap_before_s": gap_s,
            "wheels": wheels})
        index += 1
