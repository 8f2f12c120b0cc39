"""Trigger and segmentation: frame batches in, passages and per-wheel windows out.

Usage::

    seg = Segmenter(layout, params=SegmentationParams(), train=None)
    events = seg.feed("foot", first_sample_index, t0_s, wavelengths_nm)
    events += seg.flush()

``events`` are :class:`PassageStarted`, :class:`~schemas.messages.WheelWindow`,
:class:`~schemas.messages.PassageProgress` (while a passage is open, every 20 ms of
stream time when something changed) and :class:`~schemas.messages.PassageRecord`, in time
order; any split of the same samples into ``feed`` calls gives identical events.

The progress promise: every axle whose middle-of-array time is at or before
``t_known_s`` is among the first ``axles_published`` axles, and both windows of each of
those came out before the progress event (see :mod:`.progress` for the bounds).
"""

from pipeline.segmentation.params import SegmentationParams, TrainInfo, parse_train
from pipeline.segmentation.segmenter import Event, Segmenter
from schemas.messages import PassageStarted

__all__ = ["Event", "PassageStarted", "SegmentationParams", "Segmenter", "TrainInfo", "parse_train"]
