"""Shared by the detector benches: simulate a scenario and segment it in process, exactly
as the live services would (simulator blocks -> streaming Segmenter)."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from interrogator_sim import SimBlock, Simulator, load_scenario  # noqa: E402
from pipeline.segmentation import Segmenter  # noqa: E402
from schemas.messages import PassageRecord, WheelWindow  # noqa: E402


def simulate_and_segment(layout, scenario):
    """Simulate ``scenario`` (dict or Scenario), segment it, and group the windows.

    Returns
    -------
    passages : list of (PassageRecord, list of WheelWindow), in time order
    truths : list of schemas.truth.PassageTruth
    """
    if isinstance(scenario, dict):
        scenario = load_scenario(scenario)
    segmenter = Segmenter(layout)
    events, truths = [], []
    for item in Simulator(scenario, layout).stream(0.01):
        if isinstance(item, SimBlock):
            events += segmenter.feed(item.group, item.first_sample_index, item.t0_s, item.wavelengths_nm)
        else:
            truths.append(item)
    events += segmenter.flush()
    windows = [e for e in events if isinstance(e, WheelWindow)]
    passages = [e for e in events if isinstance(e, PassageRecord)]
    return [(p, [w for w in windows if w.header.passage_id == p.passage_id]) for p in passages], truths
