"""Wheel pulses on every foot grating: a Schmitt trigger per grating, block by block.

A wheel rolling over a foot grating raises its strain into a bump (sagging moment under
the load); the pulse is the stretch above ``on`` until the strain falls below ``off``, so
the short dips of a flat impact inside the bump never split it.  Its time is the centroid
of ``max(strain - off, 0)``: the influence line is symmetric about the load, so the
centroid is when the wheel is over the grating, and a narrow impact spike barely moves it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Pulse:
    """One wheel crossing one grating.

    Attributes
    ----------
    column : int
        Column of the grating in the foot group.
    centroid_index : float
        Absolute (fractional) sample index of the centroid.
    peak_ue : float
        Largest strain in the pulse, microstrain.
    n_samples : int
        Length of the pulse, samples.
    """

    column: int
    centroid_index: float
    peak_ue: float
    n_samples: int


class PulseDetector:
    """Streaming pulse finder over a fixed set of columns.

    Parameters
    ----------
    n_columns : int
    on_ue, off_ue : float
        Hysteresis thresholds, microstrain.
    min_samples : int
        Shorter pulses (read-out spikes) are dropped.
    """

    def __init__(self, n_columns: int, on_ue: float, off_ue: float, min_samples: int):
        self.on_ue = on_ue
        self.off_ue = off_ue
        self.min_samples = min_samples
        self.active = np.zeros(n_columns, dtype=bool)
        self._start = np.zeros(n_columns, dtype=np.int64)
        self._w = np.zeros(n_columns)
        self._wi = np.zeros(n_columns)
        self._peak = np.full(n_columns, -np.inf)
        self._count = np.zeros(n_columns, dtype=np.int64)

    def reset(self) -> None:
        self.active[:] = False

    def feed(self, start_index: int, strain_ue: np.ndarray, enabled: np.ndarray) -> list[Pulse]:
        """Process one block.

        Parameters
        ----------
        start_index : int
            Absolute sample index of the block's first row.
        strain_ue : np.ndarray
            Strain, microstrain, shape (n, n_columns); NaN holds the current state.
        enabled : np.ndarray
            bool, shape (n_columns,); disabled columns never start a pulse.

        Returns
        -------
        list of Pulse
            Pulses that ended in this block, in column order, then time order.
        """
        n = strain_ue.shape[0]
        above = (strain_ue > self.on_ue) & enabled
        below = strain_ue < self.off_ue
        weight = np.where(strain_ue > self.off_ue, strain_ue - self.off_ue, 0.0)
        changing = ((above & ~self.active) | (below & self.active)).any(axis=0)
        steady = self.active & ~changing
        if steady.any():
            self._accumulate(steady, 0, n, start_index, weight, strain_ue)
        if not changing.any():
            return []
        return self._transitions(np.flatnonzero(changing), start_index, above, below, weight, strain_ue)

    def _accumulate(self, cols, lo: int, hi: int, start_index: int, weight: np.ndarray,
                    strain_ue: np.ndarray) -> None:
        """Add rows [lo, hi) of ``cols`` (bool mask or index array) to their open pulses."""
        w = weight[lo:hi, cols]
        rows = np.arange(lo, hi, dtype=np.float64)
        w_sum = w.sum(axis=0)
        self._wi[cols] += rows @ w + (start_index - self._start[cols]) * w_sum
        self._w[cols] += w_sum
        seg = strain_ue[lo:hi, cols]
        self._peak[cols] = np.maximum(self._peak[cols], np.where(np.isnan(seg), -np.inf, seg).max(axis=0, initial=-np.inf))
        self._count[cols] += hi - lo

    def _transitions(self, cols: np.ndarray, start_index: int, above: np.ndarray, below: np.ndarray,
                     weight: np.ndarray, strain_ue: np.ndarray) -> list[Pulse]:
        out: list[Pulse] = []
        n = strain_ue.shape[0]
        for c in cols:
            c = int(c)
            col = [c]
            state = bool(self.active[c])
            rises = np.flatnonzero(above[:, c])
            falls = np.flatnonzero(below[:, c])
            seg_lo = row = 0
            while True:
                # jump to the next row that flips the Schmitt state
                rows = falls if state else rises
                k = int(np.searchsorted(rows, row))
                if k == rows.size:
                    break
                row = int(rows[k])
                if state:
                    self._accumulate(col, seg_lo, row, start_index, weight, strain_ue)
                    pulse = self._finish(c)
                    if pulse is not None:
                        out.append(pulse)
                else:
                    seg_lo = row
                    self._start[c] = start_index + row
                    self._w[c] = self._wi[c] = 0.0
                    self._peak[c] = -np.inf
                    self._count[c] = 0
                state = not state
            if state:
                self._accumulate(col, seg_lo, n, start_index, weight, strain_ue)
            self.active[c] = state
        return out

    def _finish(self, c: int) -> Pulse | None:
        if self._count[c] < self.min_samples or self._w[c] <= 0:
            return None
        return Pulse(c, float(self._start[c] + self._wi[c] / self._w[c]), float(self._peak[c]),
                     int(self._count[c]))
