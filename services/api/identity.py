"""Which physical wheel a verdict is about, across passages and sites.

Identity rule: a wheel is ``(vehicle, axle_in_vehicle, side)`` with
``vehicle = "<train_id>-<vehicle number>"``, where ``train_id`` comes from the passage
(``train.json`` via segmentation) and the vehicle number and axle-in-vehicle from the
passage's :class:`~schemas.messages.AxleRecord`.  Without a ``train_id`` or without axle
grouping the wheel has no identity: its verdict is kept with the passage but it has no
history, no damage score and no repeat-offender escalation.  The rule assumes a
``train_id`` names a fixed consist that runs in the same orientation (left/right and the
vehicle numbering are counted in the direction of travel from the leading axle).
"""

from __future__ import annotations

from schemas.messages import PassageRecord


def vehicle_name(train_id: str, vehicle: int) -> str:
    return f"{train_id}-{vehicle}"


def wheel_identity(passage: PassageRecord, axle_index: int) -> tuple[str, int] | None:
    """``(vehicle, axle_in_vehicle)`` of an axle of a passage, or ``None`` when unknown."""
    if passage.train_id is None:
        return None
    axle = next((a for a in passage.axles if a.index == axle_index), None)
    if axle is None or axle.vehicle is None or axle.axle_in_vehicle is None:
        return None
    return vehicle_name(passage.train_id, axle.vehicle), axle.axle_in_vehicle
