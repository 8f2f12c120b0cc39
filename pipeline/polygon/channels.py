"""The three measuring layouts of one rail as signal channels (thesis section 4.3.1).

* ``rosette``: one shear channel from the web +-45 deg gratings of the two shear sections
  (Eq. 4.92): per section and face ``eps(+45) - eps(-45)``, averaged over the faces, and the
  difference of the two sections (the load between the sections), halved.
* ``vertical``: one channel per sleeper with web vertical gratings, the mean of the faces.
* ``rail_base``: one channel per foot grating of one sleeper bay (thesis SBL1..5).

A channel is a list of parts, each the mean of interchangeable members (one per web face),
so a lost grating on one face leaves the channel usable from the other face.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from schemas.layout import Layout

LAYOUTS = ("rosette", "vertical", "rail_base")

Member = tuple[tuple[str, float], ...]  # (sensor id, coefficient) summed into one member signal


@dataclass(frozen=True)
class Channel:
    """One output of a layout on one rail.

    ``parts``: (coefficient, members); the channel is the sum over parts of the coefficient
    times the mean of the part's usable members.  ``position_class`` names the calibration
    entry that applies (rail-base channels differ with their place in the bay).
    """

    layout: str
    name: str
    group: str
    x_m: float
    position_class: str
    parts: tuple[tuple[float, tuple[Member, ...]], ...]

    @property
    def key(self) -> str:
        return f"{self.layout}/{self.name}"

    def combine(self, columns: dict[str, np.ndarray]) -> np.ndarray | None:
        """Channel signal from grating columns (id -> strain of any shape, NaN = lost).

        Lost gratings of a part are skipped (the part is the mean of its usable members);
        NaN where a part has no usable member, None if the layout lacks a part's gratings.
        """
        total = None
        for coefficient, members in self.parts:
            signals = [sum(c * columns[sid] for sid, c in m) for m in members
                       if all(sid in columns for sid, _ in m)]
            if not signals:
                return None
            if len(signals) == 1:
                part = signals[0]
            else:
                with warnings.catch_warnings():  # every member lost: NaN, as marked
                    warnings.simplefilter("ignore", RuntimeWarning)
                    part = np.nanmean(np.stack(signals), axis=0)
            total = coefficient * part if total is None else total + coefficient * part
        return total

def _bay_of(layout: Layout, x_m: float) -> tuple[float, float]:
    sleepers = layout.sleepers_x_m
    i = int(np.clip(np.searchsorted(sleepers, x_m, side="right") - 1, 0, len(sleepers) - 2))
    return sleepers[i], sleepers[i + 1]


def rail_base_bay(layout: Layout, rail: str, bay_m: tuple[float, float] | None) -> tuple[float, float]:
    """The sleeper bay of the rail-base layout: ``bay_m`` if given, else the bay holding the
    rail's web rosettes, else the middle bay."""
    if bay_m is not None:
        return bay_m
    rosettes = [s.x_m for s in layout.sensors if s.rail == rail and s.mount == "web_rosette"]
    if rosettes:
        return _bay_of(layout, float(np.mean(rosettes)))
    sleepers = layout.sleepers_x_m
    mid = len(sleepers) // 2
    return sleepers[mid - 1], sleepers[mid]


def rail_channels(layout: Layout, rail: str, bay_m: tuple[float, float] | None = None) -> list[Channel]:
    """Every layout channel of one rail that the layout's non-faulty gratings can form."""
    sensors = [s for s in layout.sensors if s.rail == rail and not s.faulty]
    channels: list[Channel] = []

    sections = sorted({s.x_m for s in sensors if s.mount == "web_rosette"})
    section_parts = []
    for x in sections:
        faces = []
        for face in ("field", "gauge"):
            by_angle = {s.angle_deg: s for s in sensors
                        if s.mount == "web_rosette" and s.x_m == x and s.face == face}
            if 45 in by_angle and -45 in by_angle:
                faces.append(((by_angle[45].id, 1.0), (by_angle[-45].id, -1.0)))
        if faces:
            section_parts.append((x, tuple(faces)))
    if len(section_parts) == 2:
        (xa, faces_a), (xb, faces_b) = section_parts
        group = next(s.group for s in sensors if s.mount == "web_rosette")
        ids = sorted(sid for f in faces_a + faces_b for sid, _ in f)
        names = f"{ids[0]}..{ids[-1]}"
        channels.append(Channel("rosette", names, group, (xa + xb) / 2, "rosette",
                                ((0.5, faces_a), (-0.5, faces_b))))

    for x in sorted({s.x_m for s in sensors if s.mount == "web_vertical"}):
        members = tuple(((s.id, 1.0),) for s in sensors if s.mount == "web_vertical" and s.x_m == x)
        group = next(s.group for s in sensors if s.mount == "web_vertical" and s.x_m == x)
        channels.append(Channel("vertical", "+".join(m[0][0] for m in members), group, x, "vertical",
                                ((1.0, members),)))

    start, end = rail_base_bay(layout, rail, bay_m)
    tolerance = 1e-6
    for s in sorted((s for s in sensors if s.mount == "foot"), key=lambda s: s.x_m):
        if start - tolerance <= s.x_m <= end + tolerance:
            fraction = min(s.x_m - start, end - s.x_m) / (end - start)
            position_class = f"rail_base@{round(fraction * 4) / 4:.2f}"
            channels.append(Channel("rail_base", s.id, s.group, s.x_m, position_class,
                                    ((1.0, (((s.id, 1.0),),)),)))
    return channels
