"""Offline runs of the live pipeline (``trackside analyze``, ``trackside replay``).

The samples of a recording are fed to the same :class:`~pipeline.segmentation.Segmenter`
and :class:`~pipeline.detect.PassageDetector` the live services call, groups interleaved in
time as an interrogator sends them; the segmenter gives the same events for any blocking.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pipeline.detect import DetectorConfig, PassageDetector, SiteState
from pipeline.segmentation import Segmenter
from schemas.layout import Layout
from schemas.messages import (PassageProgress, PassageRecord, PassageStarted, Report, WheelVerdict,
                              WheelWindow, build_report)
from services.interchange import interleaved_blocks, read_recording_dir


@dataclass
class AnalysisResult:
    passages: list[PassageRecord]
    verdicts: list[WheelVerdict]  # final, every wheel
    early_verdicts: list[WheelVerdict]  # as a live worker publishes them before the train has left
    windows: dict[str, list[WheelWindow]]
    site_state: SiteState | None


def run_pipeline(layout: Layout, blocks, config: DetectorConfig, software_version: str,
                 train: dict | None = None, site_state: SiteState | None = None,
                 live_clock: dict[str, tuple[int, float]] | None = None,
                 live_segmenter_train: dict | None = None) -> AnalysisResult:
    """Segment a block stream and detect every passage, exactly as the live services do.

    A replay gives the live segmenter's clock (``PassageRecord.clock``) and the train facts
    it had (``PassageStarted.train``): the segmenter then runs on them, and ``train`` (the
    worker's, from the train describer) goes to the detectors only.
    """
    if live_clock is not None:
        seg = Segmenter(layout, train=live_segmenter_train, clock=live_clock)
    else:  # offline input, or a recording made before the live clock was recorded
        seg = Segmenter(layout, train=train)
    windows: dict[str, list[WheelWindow]] = {}
    passages: list[PassageRecord] = []
    verdicts: list[WheelVerdict] = []
    early: list[WheelVerdict] = []
    detectors: dict[str, PassageDetector] = {}

    def consume(events):
        nonlocal site_state
        for ev in events:
            if isinstance(ev, PassageStarted):
                detectors[ev.passage_id] = PassageDetector(layout, ev, config, site_state, software_version,
                                                           train=train)
            elif isinstance(ev, WheelWindow):
                windows.setdefault(ev.header.passage_id, []).append(ev)
                early.extend(detectors[ev.header.passage_id].add_window(ev).verdicts)
            elif isinstance(ev, PassageProgress):
                early.extend(detectors[ev.passage_id].add_progress(ev).verdicts)
            elif isinstance(ev, PassageRecord):
                passages.append(ev)
                result = detectors.pop(ev.passage_id).finish(ev)
                site_state = result.site_state
                verdicts.extend(result.verdicts)

    for group, first, t0, values in blocks:
        consume(seg.feed(group, first, t0, values))
    consume(seg.flush())
    return AnalysisResult(passages, verdicts, early, windows, site_state)


def analyze_dir(directory: Path, software_version: str,
                config: DetectorConfig | None = None) -> Report:
    layout, groups, train = read_recording_dir(directory)
    result = run_pipeline(layout, interleaved_blocks(groups), config or DetectorConfig(),
                          software_version, train=train)
    return build_report(result.passages, result.verdicts, software_version)
