"""Offline runs of the live pipeline (``trackside analyze``, ``trackside replay``).

The samples of a recording are fed to the same :class:`~pipeline.segmentation.Segmenter`
and :func:`~pipeline.detect.detect_passage` the live services call, in blocks of the size
the live stream uses, groups interleaved in time as an interrogator sends them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pipeline.detect import DetectorConfig, SiteState, detect_passage
from pipeline.segmentation import Segmenter
from schemas.layout import Layout
from schemas.messages import PassageRecord, Report, WheelVerdict, WheelWindow, build_report
from services.interchange import interleaved_blocks, read_recording_dir


@dataclass
class AnalysisResult:
    passages: list[PassageRecord]
    verdicts: list[WheelVerdict]
    windows: dict[str, list[WheelWindow]]
    site_state: SiteState | None


def run_pipeline(layout: Layout, blocks, config: DetectorConfig, software_version: str,
                 train: dict | None = None, site_state: SiteState | None = None) -> AnalysisResult:
    """Segment a block stream and detect every passage, exactly as the live services do."""
    seg = Segmenter(layout, train=train)
    windows: dict[str, list[WheelWindow]] = {}
    passages: list[PassageRecord] = []
    verdicts: list[WheelVerdict] = []

    def consume(events):
        nonlocal site_state
        for ev in events:
            if isinstance(ev, WheelWindow):
                windows.setdefault(ev.header.passage_id, []).append(ev)
            elif isinstance(ev, PassageRecord):
                passages.append(ev)
                result = detect_passage(layout, ev, windows.get(ev.passage_id, []), config,
                                        site_state, software_version, train=train)
                site_state = result.site_state
                verdicts.extend(result.verdicts)

    for group, first, t0, values in blocks:
        consume(seg.feed(group, first, t0, values))
    consume(seg.flush())
    return AnalysisResult(passages, verdicts, windows, site_state)


def analyze_dir(directory: Path, software_version: str,
                config: DetectorConfig | None = None) -> Report:
    layout, groups, train = read_recording_dir(directory)
    result = run_pipeline(layout, interleaved_blocks(groups), config or DetectorConfig(),
                          software_version, train=train)
    return build_report(result.passages, result.verdicts, software_version)
