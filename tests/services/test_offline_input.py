"""`trackside analyze` refuses unusable input with one line on stderr and exit status 2."""

import json
import subprocess
import sys

import numpy as np
import pytest

from schemas.layout import default_layout, hybrid_layout
from services.interchange import InputError, interleaved_blocks, read_group_csv


def _write_csv(path, columns, rows):
    lines = [",".join(columns)] + [",".join(r) for r in rows]
    path.write_text("\n".join(lines) + "\n")


def _folder(tmp_path, foot_rows=None, foot_columns=None):
    layout = default_layout()
    (tmp_path / "layout.json").write_text(json.dumps(hybrid_layout()))
    foot_ids = [s.id for s in layout.sensors_in("foot")]
    web_ids = [s.id for s in layout.sensors_in("web")]
    cols = foot_columns or ["t_s"] + foot_ids
    rows = foot_rows or [[f"{k / 5000:.4f}"] + ["1527.00012"] * (len(cols) - 1) for k in range(20)]
    _write_csv(tmp_path / "foot.csv", cols, rows)
    _write_csv(tmp_path / "web.csv", ["t_s"] + web_ids,
               [[f"{k / 1000:.4f}"] + ["1530.00001"] * len(web_ids) for k in range(4)])
    return tmp_path


def test_empty_cells_are_lost_peaks_and_columns_follow_the_layout(tmp_path):
    layout = default_layout()
    ids = [s.id for s in layout.sensors_in("foot")]
    cols = ["t_s"] + list(reversed(ids))
    rows = [["0.0000"] + [""] + ["1527.5"] * (len(ids) - 2) + [""],
            ["0.0002"] + [f"{1500 + j}.0" for j in range(len(ids))]]
    _write_csv(tmp_path / "foot.csv", cols, rows)
    g = read_group_csv(tmp_path / "foot.csv", layout, "foot")
    assert np.isnan(g.wavelengths_nm[0, -1]) and np.isnan(g.wavelengths_nm[0, 0])
    assert g.wavelengths_nm[1, 0] == 1500 + len(ids) - 1  # reversed header mapped back to layout order
    assert list(g.sample_index()) == [0, 1]


@pytest.mark.parametrize("edit, message", [
    (lambda cols, rows: (cols[:1] + ["XX99"] + cols[2:], rows), "unknown sensor id 'XX99'"),
    (lambda cols, rows: (cols, rows[:5] + [rows[3]] + rows[6:]), "non-monotonic time at line 7"),
    (lambda cols, rows: (["time"] + cols[1:], rows), "first column must be t_s"),
    (lambda cols, rows: (cols, rows[:2] + [["0.0004", "abc"] + rows[2][2:]] + rows[3:]), "not a numeric CSV"),
])
def test_unusable_csv_is_refused_with_a_reason(tmp_path, edit, message):
    layout = default_layout()
    cols = ["t_s"] + [s.id for s in layout.sensors_in("foot")]
    rows = [[f"{k / 5000:.4f}"] + ["1527.0"] * (len(cols) - 1) for k in range(10)]
    cols, rows = edit(cols, rows)
    _write_csv(tmp_path / "foot.csv", cols, rows)
    with pytest.raises(InputError, match=message):
        read_group_csv(tmp_path / "foot.csv", layout, "foot")


@pytest.mark.parametrize("breakage, message", [
    (lambda d: (d / "layout.json").unlink(), "layout.json: no such file"),
    (lambda d: (d / "web.csv").unlink(), "no web.csv"),
    (lambda d: (d / "layout.json").write_text("{"), "not valid JSON"),
    (lambda d: (d / "train.json").write_text('{"schema": "other"}'), "trackside.train/1"),
])
def test_analyze_exits_2_with_one_line_on_stderr(tmp_path, breakage, message):
    folder = _folder(tmp_path)
    breakage(folder)
    r = subprocess.run([sys.executable, "-m", "services.cli", "analyze", str(folder)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert r.stdout == ""
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("trackside analyze:")]
    assert len(lines) == 1 and message in lines[0]
    assert "Traceback" not in r.stderr


def test_blocks_never_span_a_gap_and_come_in_time_order(tmp_path):
    layout = default_layout()
    ids = [s.id for s in layout.sensors_in("foot")]
    t = np.r_[np.arange(0, 120), np.arange(200, 260)] / 5000
    rows = [[f"{x:.4f}"] + ["1527.0"] * len(ids) for x in t]
    _write_csv(tmp_path / "foot.csv", ["t_s"] + ids, rows)
    g = read_group_csv(tmp_path / "foot.csv", layout, "foot")
    blocks = list(interleaved_blocks({"foot": g}, block_s=0.01))
    firsts = [b[1] for b in blocks]
    assert firsts == [0, 50, 100, 200, 250]
    assert sum(b[3].shape[0] for b in blocks) == 180
