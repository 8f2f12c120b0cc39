"""Helpers for the simulator tests: build scenario dicts, run them, collect the output."""

from __future__ import annotations

import numpy as np

from interrogator_sim import SimBlock, Simulator, load_scenario
from schemas.layout import default_layout

QUIET_READOUT = {"noise_pm": 0.0, "temperature_offset_pm": 0.0, "drift_common_pm": 0.0,
                 "drift_per_grating_pm": 0.0}


def scenario_dict(trains: list[dict], seed: int = 5, **extra) -> dict:
    return {"schema": "trackside.scenario/1", "seed": seed, "quiet_before_s": 0.5,
            "quiet_after_s": 0.2, "trains": trains, **extra}


def one_car(speed_kmh: float, wheels: dict | None = None, direction: str = "+x") -> dict:
    return {"consist": "emu8", "vehicles": 1, "speed_kmh": speed_kmh, "direction": direction,
            "gap_before_s": 0.0, "wheels": wheels or {}}


def run(data: dict, block_s: float = 0.01):
    """Simulate; return ({group: (t_s, wavelengths)}, [PassageTruth], simulator)."""
    sim = Simulator(load_scenario(data), default_layout())
    parts: dict[str, list] = {}
    truths = []
    for item in sim.stream(block_s):
        if isinstance(item, SimBlock):
            rate = sim.layout.group(item.group).rate_hz
            t = item.t0_s + np.arange(len(item.wavelengths_nm)) / rate
            parts.setdefault(item.group, []).append((t, item.wavelengths_nm))
        else:
            truths.append(item)
    out = {g: (np.concatenate([p[0] for p in v]), np.concatenate([p[1] for p in v]))
           for g, v in parts.items()}
    return out, truths, sim
