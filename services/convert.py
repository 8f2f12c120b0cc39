"""Conversion between interchange folders and MCAP recordings (``trackside import`` /
``trackside export``).

Samples go across bit for bit: wavelengths in both directions (the recording keeps float64
whenever the int32 form would lose a digit), times to the nanosecond.  Exported ``t_s`` is
printed with nine decimals, and imported ``t_s`` is parsed as a decimal string, because a
float64 cannot hold Unix seconds to the nanosecond.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from schemas import frames
from schemas import recording as rec
from schemas.layout import Layout, LayoutError, parse_layout
from services.interchange import InputError, read_recording_dir
from services.recorder import PassageRecorder, RecordingError, read_messages, read_metadata
from services.runtime import SOFTWARE_VERSION

BATCH_S = 0.01


def _t_ns_column(csv_path: Path) -> np.ndarray:
    """The ``t_s`` column of a CSV as integer nanoseconds, parsed as decimal text."""
    text = csv_path.read_bytes()
    if csv_path.suffix == ".gz":
        import gzip
        text = gzip.decompress(text)
    out = []
    for line in text.decode().splitlines()[1:]:
        if not line.strip():
            continue
        field = line.split(",", 1)[0].strip()
        sign = -1 if field.startswith("-") else 1
        whole, _, frac = field.lstrip("+-").partition(".")
        out.append(sign * (int(whole or 0) * 1_000_000_000 + int((frac + "000000000")[:9])))
    return np.asarray(out, dtype=np.int64)


def import_dir(directory: Path, out: Path) -> Path:
    """Interchange folder -> one MCAP file (layout and train facts as metadata)."""
    layout, groups, train = read_recording_dir(directory)
    layout_id = layout.layout_id()
    recorder = PassageRecorder(out, {
        rec.META_LAYOUT: {"layout": layout.model_dump(by_alias=True, mode="json")},
        rec.META_CONFIG: {"train": train or {}},
        rec.META_SOFTWARE: {"version": SOFTWARE_VERSION, "imported_from": str(directory)},
    })
    for name, g in groups.items():
        csv = next(p for p in (directory / f"{name}.csv", directory / f"{name}.csv.gz") if p.exists())
        t_ns = _t_ns_column(csv)
        index = g.sample_index()
        for s, e in _regular_runs(index, t_ns, g.rate_hz, max(1, round(BATCH_S * g.rate_hz))):
            batch = frames.FrameBatch(layout.site, name, int(index[s]), int(t_ns[s]), g.rate_hz,
                                      layout_id, g.wavelengths_nm[s:e])
            recorder.add_raw(name, int(t_ns[s]), frames.encode_compact(batch))
    return recorder.finish()


def _regular_runs(index: np.ndarray, t_ns: np.ndarray, rate_hz: float, step: int):
    """(start, end) row ranges of at most ``step`` rows whose sample indices are consecutive
    and whose times are exactly the nominal frame times from the run's first row, so that a
    batch header (first index, t0, rate) reproduces every row."""
    n = index.size
    start = 0
    while start < n:
        end = min(start + step, n)
        k = np.arange(end - start)
        nominal = t_ns[start] + np.round(k * (1e9 / rate_hz)).astype(np.int64)
        bad = np.flatnonzero((index[start:end] != index[start] + k) | (t_ns[start:end] != nominal))
        if bad.size:
            end = start + int(bad[0])
        yield start, end
        start = end


def _format_values(values: np.ndarray) -> list[str]:
    return ["" if np.isnan(v) else f"{v:.5f}" if round(v * 1e5) / 1e5 == v else repr(float(v))
            for v in values]


def export_file(path: Path, out_dir: Path) -> Path:
    """MCAP recording -> interchange folder (layout.json, one CSV per group, train.json)."""
    meta = read_metadata(path)
    try:
        layout: Layout = parse_layout(meta[rec.META_LAYOUT]["layout"], f"{path} (recorded layout)")
    except KeyError:
        raise RecordingError(f"{path}: no recorded layout (not a trackside.recording/1 file?)") from None
    except LayoutError as err:
        raise RecordingError(str(err)) from None
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "layout.json").write_text(json.dumps(layout.model_dump(by_alias=True, mode="json"), indent=1))
    train = meta.get(rec.META_CONFIG, {}).get("train")
    if train:
        (out_dir / "train.json").write_text(json.dumps(train))
    for g in layout.groups:
        ids = [s.id for s in layout.sensors_in(g.name)]
        rows = {}
        for m in read_messages(path, topics=[rec.raw_topic(g.name)]):
            for batch in frames.decode_all(m.data):
                for k, t in enumerate(batch.frame_times_ns()):
                    rows[int(t)] = batch.wavelengths_nm[k]
        if not rows:
            raise RecordingError(f"{path}: no raw frames of group {g.name!r}")
        with open(out_dir / f"{g.name}.csv", "w") as f:
            f.write(",".join(["t_s", *ids]) + "\n")
            for t in sorted(rows):
                f.write(f"{t // 1_000_000_000}.{t % 1_000_000_000:09d}," + ",".join(_format_values(rows[t])) + "\n")
    return out_dir


__all__ = ["InputError", "export_file", "import_dir"]
