"""Offline writer of interchange folders (layout.json, one CSV per group, train.json, truth.json)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from interrogator_sim.scenario import Scenario, ScenarioError
from interrogator_sim.simulator import SimBlock, Simulator
from schemas.layout import Layout
from schemas.truth import PassageTruth

TRAIN_SCHEMA = "trackside.train/1"


def _csv_rows(block: SimBlock, rate_hz: float) -> str:
    """CSV lines of one block: t_s with 7 decimals, wavelengths with 5, empty for NaN."""
    t = block.t0_s + np.arange(len(block.wavelengths_nm)) / rate_hz
    n = block.wavelengths_nm.shape[1]
    row = ",".join(["%.7f"] + ["%.5f"] * n) + "\n"
    table = np.column_stack([t, block.wavelengths_nm])
    # "nan" appears nowhere else in the text, so dropping it leaves the empty cells.
    return "".join(row % tuple(r) for r in table.tolist()).replace("nan", "")


def write_recording(scenario: Scenario, layout: Layout, out_dir: str | Path,
                    block_s: float = 0.1) -> Path:
    """Simulate a finite scenario into an interchange folder.

    Writes ``layout.json``, ``<group>.csv`` per sampling group (``t_s`` then one column per
    sensor id in layout order, 5 decimals in nm, empty cell for a lost peak), ``truth.json``
    (list of PassageTruth) and, when the first train has a ``train_id``, ``train.json``.

    Parameters
    ----------
    scenario : Scenario
        Must not be endless.
    layout : Layout
    out_dir : str or Path
        Created if missing.
    block_s : float
        Simulation block length, s (does not change the data).

    Returns
    -------
    Path
        The folder.
    """
    if scenario.endless is not None:
        raise ScenarioError("scenario: endless: an endless scenario cannot be written to a recording")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "layout.json").write_text(json.dumps(layout.model_dump(by_alias=True, mode="json"),
                                                indent=1))
    sim = Simulator(scenario, layout)
    rates = {g.name: g.rate_hz for g in layout.groups}
    truths: list[PassageTruth] = []
    files = {}
    try:
        for g in layout.groups:
            files[g.name] = (out / f"{g.name}.csv").open("w", newline="")
            ids = [s.id for s in layout.sensors_in(g.name)]
            files[g.name].write(",".join(["t_s", *ids]) + "\n")
        for item in sim.stream(block_s):
            if isinstance(item, SimBlock):
                files[item.group].write(_csv_rows(item, rates[item.group]))
            else:
                truths.append(item)
    finally:
        for f in files.values():
            f.close()
    (out / "truth.json").write_text(json.dumps(
        [t.model_dump(by_alias=True, mode="json") for t in truths], indent=1))
    if scenario.trains and scenario.trains[0].train_id is not None:
        first = scenario.trains[0]
        consist = first.consist_data()
        (out / "train.json").write_text(json.dumps({
            "schema": TRAIN_SCHEMA, "train_id": first.train_id,
            "wheel_diameter_m": consist.wheel_diameter_m,
            "axles_per_vehicle": consist.axles_per_vehicle}, indent=1))
    return out
