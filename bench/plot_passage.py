"""Draw a simulated passage's strain for chosen gratings, with the truth marked, as SVG.

    .venv/bin/python bench/plot_passage.py SCENARIO.json OUT.svg [--sensors NF09,NF11,SWO1]
        [--from T0] [--to T1]

Strain is the wavelength shift from each grating's first reading, in microstrain (using
the layout's k_pm_per_ue).  Dashed grey lines: axles passing the array middle; red lines:
flat hits (from the simulator's ground truth).  No plotting library needed.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from interrogator_sim import SimBlock, Simulator, load_scenario
from schemas.layout import default_layout

WIDTH, HEIGHT, MARGIN = 1000, 260, 50
COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#17becf")


def _collect(sim: Simulator, sensor_ids: list[str]):
    layout = sim.layout
    where = {}
    for sid in sensor_ids:
        sensor = next((s for s in layout.sensors if s.id == sid), None)
        if sensor is None:
            raise SystemExit(f"layout has no sensor {sid!r}")
        ids = [s.id for s in layout.sensors_in(sensor.group)]
        where[sid] = (sensor.group, ids.index(sid), sensor.k_pm_per_ue)
    series = {sid: ([], []) for sid in sensor_ids}
    truths = []
    for item in sim.stream(block_s=0.1):
        if not isinstance(item, SimBlock):
            truths.append(item)
            continue
        rate = layout.group(item.group).rate_hz
        t = item.t0_s + np.arange(len(item.wavelengths_nm)) / rate
        for sid, (group, col, _) in where.items():
            if group == item.group:
                series[sid][0].append(t)
                series[sid][1].append(item.wavelengths_nm[:, col])
    out = {}
    for sid, (ts, ws) in series.items():
        wl = np.concatenate(ws)
        first = wl[np.isfinite(wl)][0]
        out[sid] = (np.concatenate(ts), (wl - first) * 1000 / where[sid][2])
    return out, truths


def _polyline(t, y, t0, t1, y0, y1, colour):
    keep = (t >= t0) & (t <= t1) & np.isfinite(y)
    step = max(1, int(keep.sum() // 4000))  # enough points for the picture, small file
    px = MARGIN + (t[keep][::step] - t0) / (t1 - t0) * (WIDTH - 2 * MARGIN)
    py = HEIGHT - MARGIN - (y[keep][::step] - y0) / (y1 - y0) * (HEIGHT - 2 * MARGIN)
    pts = " ".join(f"{a:.1f},{b:.1f}" for a, b in zip(px, py))
    return f'<polyline fill="none" stroke="{colour}" stroke-width="1" points="{pts}"/>'


def render_svg(series: dict, truths: list, t0: float, t1: float) -> str:
    """SVG text: one panel with every chosen grating's strain and the truth markers."""
    values = np.concatenate([y[(t >= t0) & (t <= t1)] for t, y in series.values()])
    y0, y1 = float(np.nanmin(values)), float(np.nanmax(values))
    pad = 0.05 * (y1 - y0 or 1.0)
    y0, y1 = y0 - pad, y1 + pad

    def px(t):
        return MARGIN + (t - t0) / (t1 - t0) * (WIDTH - 2 * MARGIN)

    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH}" height="{HEIGHT}" '
             f'font-family="sans-serif" font-size="11">',
             f'<rect width="{WIDTH}" height="{HEIGHT}" fill="white"/>']
    for truth in truths:
        for axle in truth.axles:
            if t0 <= axle.t_s <= t1:
                parts.append(f'<line x1="{px(axle.t_s):.1f}" x2="{px(axle.t_s):.1f}" y1="{MARGIN}" '
                             f'y2="{HEIGHT - MARGIN}" stroke="#bbb" stroke-dasharray="3,3"/>')
            for wheel in axle.wheels:
                for flat in wheel.flats:
                    for hit in flat.hits:
                        if t0 <= hit.t_s <= t1:
                            parts.append(f'<line x1="{px(hit.t_s):.1f}" x2="{px(hit.t_s):.1f}" '
                                         f'y1="{MARGIN}" y2="{HEIGHT - MARGIN}" stroke="red"/>')
    for (sid, (t, y)), colour in zip(series.items(), COLOURS * 10):
        parts.append(_polyline(t, y, t0, t1, y0, y1, colour))
    zero = HEIGHT - MARGIN - (0 - y0) / (y1 - y0) * (HEIGHT - 2 * MARGIN)
    parts.append(f'<line x1="{MARGIN}" x2="{WIDTH - MARGIN}" y1="{zero:.1f}" y2="{zero:.1f}" stroke="black"/>')
    parts.append(f'<text x="{MARGIN}" y="{MARGIN - 8}">strain (microstrain), {y0:.0f} .. {y1:.0f}; '
                 f't = {t0:.2f} .. {t1:.2f} s; grey: axles at array middle, red: flat hits</text>')
    for i, (sid, colour) in enumerate(zip(series, COLOURS * 10)):
        parts.append(f'<text x="{WIDTH - MARGIN - 80}" y="{MARGIN + 14 * (i + 1)}" '
                     f'fill="{colour}">{sid}</text>')
    parts.append("</svg>")
    return "\n".join(parts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--sensors", default="NF09,NF11,SF09,SF11")
    parser.add_argument("--from", dest="t0", type=float)
    parser.add_argument("--to", dest="t1", type=float)
    args = parser.parse_args()
    sim = Simulator(load_scenario(args.scenario), default_layout())
    if sim.end_time_s() is None:
        raise SystemExit("an endless scenario cannot be plotted; give a finite one")
    series, truths = _collect(sim, args.sensors.split(","))
    t0 = args.t0 if args.t0 is not None else 0.0
    t1 = args.t1 if args.t1 is not None else sim.end_time_s()
    args.out.write_text(render_svg(series, truths, t0, t1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
