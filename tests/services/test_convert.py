"""Interchange folder <-> MCAP: every sample and time survives, both ways."""

import json

import numpy as np

from schemas.layout import default_layout, hybrid_layout, parse_layout
from services.convert import export_file, import_dir
from services.interchange import read_group_csv


def _write_group(path, ids, t_text, values):
    with open(path, "w") as f:
        f.write(",".join(["t_s", *ids]) + "\n")
        for t, row in zip(t_text, values):
            f.write(t + "," + ",".join("" if np.isnan(v) else f"{v:.5f}" for v in row) + "\n")


def _folder(tmp_path):
    tmp_path.mkdir()
    layout = default_layout()
    (tmp_path / "layout.json").write_text(json.dumps(hybrid_layout()))
    (tmp_path / "train.json").write_text('{"schema": "trackside.train/1", "train_id": "T1"}')
    rng = np.random.default_rng(5)
    for g in layout.groups:
        ids = [s.id for s in layout.sensors_in(g.name)]
        n = int(0.35 * g.rate_hz)
        k = np.r_[np.arange(n // 2), np.arange(n // 2 + 7, n)]  # a gap of 7 lost frames
        t_ns = 1_765_000_000_000_000_000 + np.round(k * 1e9 / g.rate_hz).astype(np.int64)
        t_ns[5] += 1300  # clock jitter on one frame
        t_text = [f"{t // 10**9}.{t % 10**9:09d}" for t in t_ns]
        lam0 = np.array([s.lambda0_nm for s in layout.sensors_in(g.name)])
        values = np.round((lam0 + rng.normal(0, 2e-3, (k.size, len(ids)))) * 1e5) / 1e5
        values[rng.random(values.shape) < 0.01] = np.nan
        _write_group(tmp_path / f"{g.name}.csv", ids, t_text, values)
    return tmp_path


def test_import_then_export_round_trips_every_sample_bit_exactly(tmp_path):
    src = _folder(tmp_path / "src")
    mcap_path = import_dir(src, tmp_path / "rec.mcap")
    out = export_file(mcap_path, tmp_path / "out")
    layout = default_layout()
    for g in layout.groups:
        a = read_group_csv(src / f"{g.name}.csv", layout, g.name)
        b = read_group_csv(out / f"{g.name}.csv", layout, g.name)
        assert a.wavelengths_nm.tobytes() == b.wavelengths_nm.tobytes()
        assert (src / f"{g.name}.csv").read_text().splitlines()[1].split(",")[0] == \
            (out / f"{g.name}.csv").read_text().splitlines()[1].split(",")[0]
        ta = [ln.split(",", 1)[0] for ln in (src / f"{g.name}.csv").read_text().splitlines()]
        tb = [ln.split(",", 1)[0] for ln in (out / f"{g.name}.csv").read_text().splitlines()]
        assert ta == tb  # times to the nanosecond, gap and jitter included
    assert json.loads((out / "train.json").read_text())["train_id"] == "T1"
    assert parse_layout(json.loads((out / "layout.json").read_text())) == parse_layout(hybrid_layout())
