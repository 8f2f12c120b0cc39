"""Which wheel carries the flat (opposite-wheel and neighbour discrimination).

A flat's impact shakes the whole wheelset: the healthy wheel at the other end of the axle
presses its own rail too, at the same moment and at the same track position (the thesis
counts 25 of its 34 false alarms there), and a big impact rings through the rail to the
gratings under the neighbouring wheels of the bogie.  The defective wheel's rail shows the
largest anomaly, so of coincident hits on different wheels of a passage the clearly weaker
ones are dropped as echoes.  Hits of similar size are all kept: two flats striking at one
instant cannot be told apart from an echo by this rule, and a missed flat costs more than
a false alarm.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class HitSummary:
    """What the discrimination needs of one confirmed hit.

    Attributes
    ----------
    wheel : (int, str)
        (axle_index, side) of the wheel whose window shows the hit.
    t_s : float
        Excitation time, s.
    t_start_s, t_stop_s : float
        Time span of the hit's anomaly dataset, s.
    peak_ue : float
        Largest normalised-strain excursion of the hit on any grating, microstrain.
    """

    wheel: tuple[int, str]
    t_s: float
    t_start_s: float
    t_stop_s: float
    peak_ue: float


def echo_source(hit: HitSummary, candidates: list[HitSummary], coincidence_s: float,
                ratio: float) -> HitSummary | None:
    """The strongest hit of another wheel that ``hit`` is an echo of, or None.

    Parameters
    ----------
    hit : HitSummary
    candidates : list of HitSummary
        Hits of the passage's wheels (those of ``hit.wheel`` are ignored).
    coincidence_s : float
        Hits whose time spans overlap once widened by this much (s) are one impact; spans,
        not excitation times, because one anomaly dataset can hold the two edge impacts of
        a flat whose strongest sample differs between the rails.
    ratio : float
        ``hit`` is an echo when its peak is below ``ratio`` times the other hit's.
    """
    sources = [c for c in candidates
               if c.wheel != hit.wheel and c.t_start_s - coincidence_s <= hit.t_stop_s
               and hit.t_start_s <= c.t_stop_s + coincidence_s and hit.peak_ue < ratio * c.peak_ue]
    return max(sources, key=lambda c: (c.peak_ue, c.wheel), default=None)
