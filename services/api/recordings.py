"""What the API reads from a passage's MCAP file: the file itself, a wheel's detector
evidence, and the rail-foot strain around each of its hits."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from schemas import frames
from schemas import recording as rec
from schemas.layout import parse_layout
from services.recorder import RecordingError, read_messages, read_metadata

STRAIN_HALF_WIDTH_S = 0.02  # around a hit: about two sleeper bays at 100 km/h
BATCH_MARGIN_S = 0.25       # raw messages (<= 0.1 s of batches) are indexed by their first frame; look this far back


class OutsideDataDir(Exception):
    """A recording path that points outside the data directory."""


def resolve_recording(path: str, data_dir: Path) -> Path:
    """The recording file at ``path`` (relative paths from the working directory), refused
    unless it lies inside ``data_dir`` once symbolic links and '..' are resolved."""
    resolved = Path(path).resolve()
    root = Path(data_dir).resolve()
    if not resolved.is_relative_to(root) or resolved.suffix != ".mcap":
        raise OutsideDataDir(f"recording path {path!r} is not an .mcap file inside the data directory")
    return resolved


def wheel_evidence(path: Path, axle_index: int, side: str) -> dict | None:
    """The ``trackside.evidence/1`` entry of one wheel (flat evidence, polygon spectrum)."""
    for m in read_messages(path, topics=[rec.TOPIC_EVIDENCE]):
        data = json.loads(m.data)
        if data.get("axle_index") == axle_index and data.get("side") == side:
            return data
    return None


def _foot_columns(path: Path, rail: str) -> tuple[str, list[str], np.ndarray, np.ndarray]:
    """Foot group name, then ids, column indices and pm-per-microstrain of the rail's foot gratings."""
    meta = read_metadata(path).get(rec.META_LAYOUT)
    if not meta or "layout" not in meta:
        raise RecordingError(f"{path}: no layout metadata")
    layout = parse_layout(meta["layout"], source=f"{path} layout metadata")
    foot = [s for s in layout.sensors if s.mount == "foot"]
    if not foot:
        raise RecordingError(f"{path}: the layout has no foot gratings")
    group = foot[0].group
    in_group = layout.sensors_in(group)
    cols = [i for i, s in enumerate(in_group) if s.mount == "foot" and s.rail == rail and not s.faulty]
    return (group, [in_group[i].id for i in cols], np.array(cols, dtype=int),
            np.array([in_group[i].k_pm_per_ue for i in cols]))


def strain_around(path: Path, rail: str, times_s: list[float],
                  half_width_s: float = STRAIN_HALF_WIDTH_S) -> list[dict]:
    """Rail-foot strain (microstrain) of one rail's gratings around each time.

    The unloaded reference is the per-grating median of the file's first raw batch, which
    the detector records from the quiet track before the train, so the values are close to
    what segmentation saw (its own baseline tracks temperature; this one does not).

    Returns
    -------
    One dict per time: ``t_s`` (the time), ``t_rel_ms`` (n,), ``gratings`` (ids),
    ``strain_ue`` (n, n_gratings) as lists, ``null`` where a peak was lost.
    """
    group, ids, cols, k = _foot_columns(path, rail)
    topic = rec.raw_topic(group)
    first = next(iter(read_messages(path, topics=[topic])), None)
    if first is None:
        raise RecordingError(f"{path}: no raw {group} data")
    reference_nm = np.nanmedian(frames.decode_all(first.data)[0].wavelengths_nm[:, cols], axis=0)
    out = []
    for t in times_s:
        start_ns = int((t - half_width_s - BATCH_MARGIN_S) * 1e9)
        end_ns = int((t + half_width_s) * 1e9)
        times, values = [], []
        for m in read_messages(path, topics=[topic], start_ns=start_ns, end_ns=end_ns):
            for batch in frames.decode_all(m.data):
                times.append(batch.frame_times_ns() / 1e9)
                values.append(batch.wavelengths_nm[:, cols])
        if not times:
            out.append({"t_s": t, "t_rel_ms": [], "gratings": ids, "strain_ue": []})
            continue
        t_all = np.concatenate(times)
        keep = np.abs(t_all - t) <= half_width_s
        strain = (np.concatenate(values)[keep] - reference_nm) * 1000.0 / k
        out.append({"t_s": t, "t_rel_ms": np.round((t_all[keep] - t) * 1e3, 3).tolist(), "gratings": ids,
                    "strain_ue": [[None if not np.isfinite(v) else round(float(v), 3) for v in row]
                                  for row in strain]})
    return out
