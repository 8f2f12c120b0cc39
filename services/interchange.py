"""Interchange recording folders (../shared/spec/interchange.md): reading and checking.

``layout.json``, one CSV per sampling group (``t_s`` then one column per sensor id, empty
cell or ``nan`` = lost peak), optional ``train.json``.  Anything unusable raises
:class:`InputError` whose message is the one line the user sees.
"""

from __future__ import annotations

import gzip
import io
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from schemas.layout import Layout, LayoutError, load_layout
from schemas.validation import read_json_object


class InputError(Exception):
    """Input that cannot be analysed; the message is the one-line reason for the user."""


@dataclass
class GroupSamples:
    group: str
    rate_hz: float
    t_s: np.ndarray  # shape (n,)
    wavelengths_nm: np.ndarray  # shape (n, n_sensors), layout column order

    def sample_index(self) -> np.ndarray:
        return np.round(self.t_s * self.rate_hz).astype(np.int64)


def _open_text(path: Path) -> str:
    raw = path.read_bytes()
    if path.suffix == ".gz":
        raw = gzip.decompress(raw)
    return raw.decode("utf-8")


def read_group_csv(path: Path, layout: Layout, group: str) -> GroupSamples:
    """One ``<group>.csv`` of an interchange folder, columns reordered to the layout."""
    try:
        text = _open_text(path)
    except (OSError, UnicodeDecodeError, gzip.BadGzipFile, EOFError) as err:
        raise InputError(f"{path}: cannot read: {err}") from None
    header, _, body = text.partition("\n")
    columns = [c.strip() for c in header.strip().split(",")]
    if not columns or columns[0] != "t_s":
        raise InputError(f"{path}: first column must be t_s, found {columns[0]!r}")
    sensors = [s.id for s in layout.sensors_in(group)]
    unknown = [c for c in columns[1:] if c not in sensors]
    if unknown:
        raise InputError(f"{path}: unknown sensor id {unknown[0]!r} for group {group!r} of the layout")
    if len(set(columns)) != len(columns):
        raise InputError(f"{path}: a column appears twice in the header")
    # Empty cells are lost peaks; np.loadtxt wants a token there.
    lines = body.replace("\r", "").strip("\n")
    if not lines:
        raise InputError(f"{path}: no samples")
    while ",," in lines:
        lines = lines.replace(",,", ",nan,")
    lines = lines.replace(",\n", ",nan\n")
    if lines.endswith(","):
        lines += "nan"
    try:
        data = np.loadtxt(io.StringIO(lines), delimiter=",", dtype=np.float64, ndmin=2)
    except ValueError as err:
        raise InputError(f"{path}: not a numeric CSV: {err}") from None
    if data.shape[1] != len(columns):
        raise InputError(f"{path}: rows have {data.shape[1]} values, header has {len(columns)} columns")
    t = data[:, 0]
    if not np.all(np.isfinite(t)):
        raise InputError(f"{path}: t_s has an empty or non-numeric value")
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        line = bad[0] + 3  # header is line 1; the offending sample is the later one
        raise InputError(f"{path}: non-monotonic time at line {line} (t_s {float(t[bad[0] + 1])} "
                         f"after {float(t[bad[0]])})")
    values = np.full((data.shape[0], len(sensors)), np.nan)
    for j, col in enumerate(columns[1:], start=1):
        values[:, sensors.index(col)] = data[:, j]
    return GroupSamples(group, layout.group(group).rate_hz, t, values)


def read_recording_dir(directory: Path) -> tuple[Layout, dict[str, GroupSamples], dict | None]:
    directory = Path(directory)
    if not directory.is_dir():
        raise InputError(f"{directory}: not a folder")
    try:
        layout = load_layout(directory / "layout.json")
    except LayoutError as err:
        raise InputError(str(err)) from None
    groups = {}
    for g in layout.groups:
        for name in (f"{g.name}.csv", f"{g.name}.csv.gz"):
            if (directory / name).exists():
                groups[g.name] = read_group_csv(directory / name, layout, g.name)
                break
        else:
            raise InputError(f"{directory}: no {g.name}.csv for group {g.name!r} of the layout")
    train = read_train(directory / "train.json") if (directory / "train.json").exists() else None
    return layout, groups, train


def read_train(path: Path) -> dict:
    """Optional ``train.json`` (``trackside.train/1``): facts a site knows from outside."""
    train = read_json_object(Path(path), InputError)
    if train.get("schema") != "trackside.train/1":
        raise InputError(f"{path}: schema must be 'trackside.train/1'")
    return train


def interleaved_blocks(groups: dict[str, GroupSamples], block_s: float = 1.0
                       ) -> Iterator[tuple[str, int, float, np.ndarray]]:
    """(group, first_sample_index, t0_s, wavelengths) blocks in time order, never spanning a
    gap in a group's samples.  The segmenter's output does not depend on the block size
    (it re-blocks on sample index); 1 s blocks only make the offline run faster than the
    live 10 ms batches."""
    cursors = []
    for g in groups.values():
        idx = g.sample_index()
        # split at gaps, then into blocks of block_s
        breaks = np.flatnonzero(np.diff(idx) != 1) + 1
        step = max(1, round(block_s * g.rate_hz))
        starts = []
        for a, b in zip(np.r_[0, breaks], np.r_[breaks, idx.size]):
            starts.extend(range(int(a), int(b), step))
            starts.append(int(b))
        bounds = sorted(set(starts))
        cursors.append((g, idx, bounds))
    order = []
    for gi, (g, _idx, bounds) in enumerate(cursors):
        for a, b in zip(bounds, bounds[1:]):
            if b > a:
                order.append((g.t_s[b - 1], gi, a, b))
    order.sort(key=lambda o: (o[0], o[1]))
    for _t_end, gi, a, b in order:
        g, idx, _ = cursors[gi]
        yield g.group, int(idx[a]), float(g.t_s[a]), g.wavelengths_nm[a:b]
