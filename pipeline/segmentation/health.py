"""Grating health: dead (no peaks), stuck (reading never moves), excluded by the layout."""

from __future__ import annotations

import numpy as np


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
        str, shape (m,): ``"ok"``, ``"dead"``, ``"stuck"`` or ``"excluded"``.
    """
    status = np.full(lost_fraction.shape, "ok", dtype=object)
    dead = lost_fraction >= dead_lost_fraction
    stuck = ~dead & (max_ptp_nm <= stuck_nm)
    status[stuck] = "stuck"
    status[dead] = "dead"
    status[faulty] = "excluded"
    return status
