"""Learned per-grating posteriors and ideal round-wheel responses of one site, persisted
between passages."""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from pipeline.flat.posterior import GratingPosterior
from schemas.validation import describe

FLAT_STATE_SCHEMA = "trackside.flat_state/1"
IDEAL_STEP_M = 0.001
"""Spacing (m) of the u grid the learned ideal response is stored on: finer than the 5 kHz
samples above 18 km/h, and the median-fused curve is smooth on that scale (the kink under
the wheel spans the ~1 cm contact patch and more)."""
IDEAL_DECIMALS = 6
"""Stored ideal values are rounded to 1e-6 microstrain/kN (1e-4 microstrain on a 100 kN
wheel, far below the 0.5 pm noise), so the state file stays small."""


def ideal_grid(half_length_m: float, step_m: float) -> np.ndarray:
    """u grid (m) from -half_length_m to +half_length_m at ``step_m`` spacing, shape (n_grid,)."""
    n = int(round(2.0 * half_length_m / step_m)) + 1
    return np.linspace(-half_length_m, half_length_m, n)


class _Derived:
    """A value computed from a frozen model's fields, kept in the model's ``__dict__``.

    Compares by identity: pydantic's ``==`` compares ``__dict__`` first and, when they differ,
    the fields alone, so what is derived never decides an equality (nor breaks it, as an
    array's elementwise ``==`` would).
    """

    __slots__ = ("value",)

    def __init__(self, value):
        self.value = value


class LearnedIdeal(BaseModel):
    """Ideal high-pass residual per kN of one grating against u, learned over passages.

    ``ue_per_kN[i]`` is the value at u = -half_length + i * step (m, the state's grid);
    None where no passage has seen that u yet.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    weight: float = Field(gt=0, description="reference wheels behind the curve "
                                             "(FlatParams.ideal_reference_load_kN)")
    ue_per_kN: list[float | None]

    @classmethod
    def of_curves(cls, weights: list[float], curves: np.ndarray) -> list[LearnedIdeal]:
        """One per row of ``curves`` (on the state's grid, NaN where unseen; shape (n, n_grid)), trusted as valid.

        Skips pydantic's per-element validation and keeps each row for :meth:`curve`.
        """
        kept = curves.copy()
        kept.setflags(write=False)
        values = kept.tolist()
        for row, point in zip(*np.nonzero(np.isnan(kept))):  # never seen there yet (the grid's ends)
            values[row][point] = None
        ideals = [cls.model_construct(weight=weight, ue_per_kN=row_values) for weight, row_values in zip(weights, values)]
        for ideal, row in zip(ideals, kept):
            ideal.__dict__["_curve"] = _Derived(row)
        return ideals

    def curve(self) -> np.ndarray:
        """``ue_per_kN`` as a read-only array, NaN where None, shape (n_grid,).

        Converted once per curve (a site's 42 curves of 901 points took 1.1 ms to convert,
        every passage): a curve no passage changed keeps its array in the next state.
        """
        derived = self.__dict__.get("_curve")
        if derived is None:
            values = np.array(self.ue_per_kN, dtype=float)
            values.setflags(write=False)
            derived = self.__dict__["_curve"] = _Derived(values)
        return derived.value


class FlatSiteState(BaseModel):
    """What the flat detector has learned at one site.

    Normal-inverse-gamma posterior of every foot grating, and (since the streaming
    detector) each grating's ideal round-wheel response on a fixed u grid, so the first
    wheels of a train are judged before the others have arrived.  The service stores
    :meth:`to_json` after every passage and hands :meth:`from_json` of it to the next call.
    Files written before the ideal was learned load with no ideal (``ideals`` empty).
    """

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    schema_: Literal["trackside.flat_state/1"] = Field(default=FLAT_STATE_SCHEMA, alias="schema")
    site: str
    layout_id: int
    passages: int = Field(default=0, ge=0, description="passages that have updated the state")
    posteriors: dict[str, GratingPosterior] = Field(default_factory=dict,
                                                    description="by grating id")
    ideal_half_length_m: float | None = Field(
        default=None, gt=0, description="the ideal grid spans u in [-h, h] (m); the own zone it was learned with")
    ideal_step_m: float = Field(default=IDEAL_STEP_M, gt=0, description="ideal grid spacing (m)")
    ideals: dict[str, LearnedIdeal] = Field(default_factory=dict, description="by grating id")

    def ideal_grid_m(self) -> np.ndarray:
        """The u grid (m) of :attr:`ideals`, shape (n_grid,); empty without a learned ideal."""
        if self.ideal_half_length_m is None:
            return np.zeros(0)
        return ideal_grid(self.ideal_half_length_m, self.ideal_step_m)

    def to_json(self) -> dict:
        """Plain JSON-able dict (floats round-trip exactly)."""
        return self.model_dump(mode="json", by_alias=True)

    @classmethod
    def from_json(cls, data: dict) -> FlatSiteState:
        """Validate a dict made by :meth:`to_json`; a bad field raises ``ValueError`` naming it."""
        try:
            state = cls.model_validate(data)
        except ValidationError as err:
            raise ValueError(describe("flat site state", err)) from None
        n = state.ideal_grid_m().size
        for gid, ideal in state.ideals.items():
            if len(ideal.ue_per_kN) != n:
                raise ValueError(f"flat site state: ideals.{gid}.ue_per_kN has {len(ideal.ue_per_kN)} "
                                 f"values, the grid has {n}")
        return state
