"""What segmentation publishes: wheel windows, passage records with axle and health data."""

from __future__ import annotations

import numpy as np

from pipeline.segmentation.axles import AxlePass
from pipeline.segmentation.grouping import axle_positions_m, group_axles
from pipeline.segmentation.health import OK, STATUS_NAMES, grating_status
from pipeline.segmentation.windows import GroupPart
from schemas.messages import (AxleRecord, GroupWindowHeader, PassageRecord, SensorHealth, WheelWindow,
                              WindowHeader)


def direction_of(axles: list[AxlePass]) -> str:
    """Travel direction of a train from its leading axle (``+x`` when there is none)."""
    return "-x" if axles and axles[0].velocity_mps < 0 else "+x"


def wheel_window(header_fields: dict, parts: dict[str, GroupPart], rates_hz: dict[str, float]) -> WheelWindow:
    """Assemble a :class:`WheelWindow` from the cut group parts, in layout group order.

    Parameters
    ----------
    header_fields : dict
        Every :class:`WindowHeader` field except ``groups``.
    parts : dict
        Group name -> its part of the window (in layout order).
    rates_hz : dict
        Group name -> sample rate.
    """
    groups = [GroupWindowHeader(group=name, rate_hz=rates_hz[name], first_sample_index=part.first_index,
                                t0_s=part.t0_s, sensor_ids=part.sensor_ids,
                                frame_count=part.strain_ue.shape[0])
              for name, part in parts.items()]
    return WheelWindow(header=WindowHeader(**header_fields, groups=groups),
                       strain_ue={name: part.strain_ue for name, part in parts.items()})


def axle_records(axles: list[AxlePass], t_mid_s: list[float], bogie_tolerance: float,
                 axles_per_vehicle: int | None) -> tuple[list[AxleRecord], float]:
    """Axle records (numbered from the leading axle) and the train's acceleration, m/s2.

    Parameters
    ----------
    axles : list of AxlePass
        In passing order; their times on any one clock.
    t_mid_s : list of float
        When each axle passed the middle of the array, recording clock.
    bogie_tolerance : float
        See :func:`~pipeline.segmentation.grouping.group_axles`.
    axles_per_vehicle : int, optional
        From ``train.json``.
    """
    if not axles:
        return [], 0.0
    t = np.array([a.t_mid_s for a in axles])
    speed = np.abs([a.velocity_mps for a in axles])
    accel = float(np.polyfit(t - t[0], speed, 1)[0]) if len(axles) >= 2 and np.ptp(t) > 0 else 0.0
    grouping = group_axles(axle_positions_m(t, speed), bogie_tolerance, axles_per_vehicle)
    records = [AxleRecord(index=i + 1, t_s=t_mid_s[i], speed_kmh=float(speed[i]) * 3.6,
                          vehicle=grouping[i][0] if grouping else None,
                          axle_in_vehicle=grouping[i][1] if grouping else None)
               for i in range(len(axles))]
    return records, accel


def grating_health(lost_fraction: np.ndarray, max_ptp_nm: np.ndarray, faulty: np.ndarray,
                   status_at_start: np.ndarray | None, dead_lost_fraction: float,
                   stuck_nm: float) -> tuple[np.ndarray, np.ndarray]:
    """Status code (see :mod:`.health`) and lost fraction (in [0, 1]) of one group's
    gratings over (part of) a passage, arrays of shape (m,).

    A grating found dead or stuck before the passage (and so left out of it) keeps that
    status; one that delivered nothing at all during the passage is dead.
    """
    lost = np.fmax(np.fmin(lost_fraction, 1.0), 0.0)  # clipped to [0, 1], NaN (nothing observed) to 1
    status = grating_status(lost, max_ptp_nm, faulty, dead_lost_fraction, stuck_nm)
    if status_at_start is not None:
        status = np.where((status_at_start != OK) & (status == OK), status_at_start, status)
    return status, lost


def sensor_health(ids: list[str], lost_fraction: np.ndarray, max_ptp_nm: np.ndarray, faulty: np.ndarray,
                  status_at_start: np.ndarray | None, dead_lost_fraction: float,
                  stuck_nm: float) -> tuple[list[SensorHealth], list[str]]:
    """Health of one group's gratings over a passage (see :func:`grating_health`), and a
    note for every dead or stuck one."""
    status, lost = grating_health(lost_fraction, max_ptp_nm, faulty, status_at_start, dead_lost_fraction,
                                  stuck_nm)
    names = [STATUS_NAMES[code] for code in status.tolist()]
    health = [SensorHealth(sensor_id=sid, status=names[i], lost_fraction=float(lost[i]))
              for i, sid in enumerate(ids)]
    notes = [f"grating {sid} {names[i]}, excluded" for i, sid in enumerate(ids)
             if names[i] in ("dead", "stuck")]
    return health, notes


def passage_record(fields: dict, axles: list[AxleRecord], acceleration_mps2: float,
                   health: list[SensorHealth], notes: list[str], observations: list[str]) -> PassageRecord:
    """Assemble the ``trackside.passage/1`` record.

    ``fields``: passage_id, site, layout_id, t_start_s, t_end_s, direction, train_id, clock.
    """
    return PassageRecord(**fields, axle_count=len(axles), axles=axles,
                         acceleration_mps2=acceleration_mps2, degraded=notes, observations=observations,
                         sensor_health=health)
