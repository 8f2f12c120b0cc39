"""The owner's MCAP file of one passage while the passage is open.

A :class:`PassageFile` is a :class:`~services.recorder.PassageRecorder` fed from the
passage's raw spool: the raw spooled before ownership (the 14 s pre-trigger margin, ~0.2 s
to write) is copied in a few batches at a time between messages, so the verdicts of windows
arriving meanwhile are not held up behind it; batches are written in spool order (replay
reads raw in file order).  Beside the raw, each batch gets a strain preview for Foxglove,
zeroed on the file's first quiet second; the margin's preview (~0.8 s of CPU) waits until
:meth:`finish`, after the verdicts are out.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable
from itertools import islice
from pathlib import Path

import numpy as np

from schemas import frames
from schemas.layout import Layout
from services.recorder import PassageRecorder
from services.workers import RawSpool

# Spooled batches read at most for the preview's zero: the first 2 s of both groups at 10 ms a batch.
BASELINE_BATCHES = 400


def quiet_baseline(layout: Layout, batches: Iterable[frames.FrameBatch]) -> dict[str, np.ndarray]:
    """Per group, the median reading over the first second of the file: the zero of the
    strain preview (the detectors use the segmentation's own baseline, not this).

    ``batches`` is read only until every group has its second (decoding the spool's first
    400 batches took ~25 ms at each passage's start, in the worker's message loop); their
    wavelengths may be as stored (``frames.decode(convert=False)``): only those read are converted.
    """
    first: dict[str, list[np.ndarray]] = {g.name: [] for g in layout.groups}
    frames_seen = dict.fromkeys(first, 0)
    wanted = {g.name: g.rate_hz for g in layout.groups}
    for b in batches:
        if b.group in first and frames_seen[b.group] < wanted[b.group]:
            first[b.group].append(frames.to_nm(b.wavelengths_nm))
            frames_seen[b.group] += b.frame_count
            if all(frames_seen[g] >= wanted[g] for g in wanted):
                break
    out = {}
    for g in layout.groups:
        lam0 = np.array([s.lambda0_nm for s in layout.sensors_in(g.name)])
        if first[g.name]:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN column: dead grating
                base = np.nanmedian(np.vstack(first[g.name]), axis=0)
            out[g.name] = np.where(np.isnan(base), lam0, base)
        else:
            out[g.name] = lam0
    return out


class PassageFile(PassageRecorder):
    """A passage's recording, its raw copied from ``spool`` (see the module docstring)."""

    def __init__(self, path: Path, metadata: dict[str, dict], layout: Layout, spool: RawSpool):
        super().__init__(path, metadata)
        self._layout = layout
        self._spool = spool
        self._baseline_nm = quiet_baseline(layout, (frames.decode(b, convert=False)
                                                    for b in islice(spool, BASELINE_BATCHES)))
        self._copy = spool.reader()
        self._margin_batches = spool.count  # spooled before ownership: preview deferred
        self._preview_backlog = 0

    @property
    def raw_pending(self) -> int:
        """Spooled batches not yet in the file."""
        return self._copy.pending

    def copy_raw(self, limit: int | None = None) -> None:
        """Copy up to ``limit`` (default: all) of the pending spooled batches into the file."""
        first = self._copy.taken
        for position, stored in enumerate(self._copy.take(limit), start=first):
            deferred = position < self._margin_batches
            batch = frames.decode(stored, convert=not deferred)  # deferred: only group and time read
            self.add_raw(batch.group, batch.t0_ns, stored)
            if deferred:
                self._preview_backlog += 1
            else:
                self._add_preview(batch)

    def add_latest(self, batch: frames.FrameBatch, stored: bytes) -> None:
        """Record the batch just spooled (``stored``, decoded as ``batch``) when nothing is
        pending before it: from the caller's copy, without reading it back from the spool."""
        if self.raw_pending != 1:
            raise ValueError(f"{self.raw_pending} batches are pending: the latest must wait its turn")
        self._copy.skip(stored)
        self.add_raw(batch.group, batch.t0_ns, stored)
        self._add_preview(batch)

    def _add_preview(self, batch: frames.FrameBatch) -> None:
        sensors = self._layout.sensors_in(batch.group)
        self.add_strain_preview(batch, [s.id for s in sensors], self._baseline_nm[batch.group],
                                np.array([s.k_pm_per_ue for s in sensors]))

    def finish(self) -> Path:
        """Copy what is pending, write the deferred preview, finish the file."""
        if not self.finished:
            self.copy_raw()
            for stored in islice(self._spool, self._preview_backlog):
                self._add_preview(frames.decode(stored))
            self._preview_backlog = 0
            self._copy.close()
        return super().finish()

    def abandon(self) -> None:
        """Finish and delete the file (another worker records the passage)."""
        self._copy.close()
        super().finish().unlink(missing_ok=True)
