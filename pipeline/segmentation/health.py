"""Grating health: dead (no peaks), stuck (reading never moves), excluded by the layout."""

from __future__ import annotations

import numpy as np

from pipeline.segmentation.stream import all_set, ring_slots

# grating status codes: STATUS_NAMES[code]; OK is 0 so that a nonzero code is a problem
STATUS_NAMES = ("ok", "stuck", "dead", "excluded")
OK, STUCK, DEAD, EXCLUDED = range(4)


def grating_status(lost_fraction: np.ndarray, max_ptp_nm: np.ndarray, faulty: np.ndarray,
                   dead_lost_fraction: float, stuck_nm: float) -> np.ndarray:
    """Status of every grating of one group.

    Parameters
    ----------
    lost_fraction : np.ndarray
        Share of lost samples, shape (m,); NaN where nothing was observed (then "ok":
        there is no evidence against the grating).
    max_ptp_nm : np.ndarray
        Largest in-block wavelength range, nm, shape (m,); NaN where nothing was observed.
    faulty : np.ndarray
        bool, shape (m,): ``faulty: true`` in the layout.
    dead_lost_fraction : float
    stuck_nm : float

    Returns
    -------
    np.ndarray
        int8 status codes, shape (m,): ``OK``, ``STUCK``, ``DEAD`` or ``EXCLUDED`` (names in
        ``STATUS_NAMES``).
    """
    dead = lost_fraction >= dead_lost_fraction
    stuck = max_ptp_nm <= stuck_nm
    return np.where(faulty, EXCLUDED, np.where(dead, DEAD, np.where(stuck, STUCK, OK))).astype(np.int8)


class HealthSoFar:
    """Lost samples and largest in-block range of one group's gratings, block by block
    from a passage start on (each block of a :class:`~.baseline.BlockHistory` counted once).

    Parameters
    ----------
    n_sensors : int
    t_from_s : float
        Blocks with mid time from here on are counted.
    """

    def __init__(self, n_sensors: int, t_from_s: float):
        self.t_upto_s = t_from_s
        self.next_push: int | None = None  # the history's push count to look at next
        self.blocks = 0
        self.lost = np.zeros(n_sensors, dtype=np.int64)
        self.ptp = np.full(n_sensors, -np.inf)

    def extend(self, history, t_s: float) -> None:
        """Count the blocks of ``history`` with mid time in ``[t_upto_s, t_s)``.

        Only blocks pushed since the last call are looked at (those up to the last one
        before ``t_s``), so a long passage costs no more per call than a short one."""
        if self.next_push is None:
            self.next_push = max(0, history.pushed - history.capacity)
        slots = ring_slots(self.next_push, history.pushed - self.next_push, history.capacity)
        t_mid = history.t_mid[slots]
        if all_set(t_mid[1:] >= t_mid[:-1]):
            # block times only increase (no clock jump among them): the blocks counted
            # are one slice, read without masks and copies
            lo, hi = np.searchsorted(t_mid, (self.t_upto_s, t_s)).tolist()
            self.next_push += hi
            counted = slice(lo, max(lo, hi))
        else:
            before = np.flatnonzero(t_mid < t_s)
            if before.size:
                self.next_push += int(before[-1]) + 1
            counted = np.flatnonzero((t_mid >= self.t_upto_s) & (t_mid < t_s))
        self.t_upto_s = max(self.t_upto_s, t_s)
        lost, ptp = history.lost[slots][counted], history.ptp[slots][counted]
        self.blocks += len(lost)
        self.lost += lost.sum(axis=0)
        self.ptp = np.fmax(self.ptp, np.fmax.reduce(ptp, axis=0, initial=-np.inf))

    def lost_fraction(self, block_len: int) -> np.ndarray:
        """Share of samples lost per grating, shape (m,); NaN before any block."""
        if self.blocks == 0:
            return np.full(self.lost.shape, np.nan)
        return self.lost / (self.blocks * block_len)

    def max_ptp(self) -> np.ndarray:
        """Largest in-block range per grating, nm, shape (m,); NaN where none was seen."""
        return np.where(np.isfinite(self.ptp), self.ptp, np.nan)
