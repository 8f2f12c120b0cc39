"""Learned per-grating posteriors of one site, persisted between passages."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from pipeline.flat.posterior import GratingPosterior
from schemas.validation import describe

FLAT_STATE_SCHEMA = "trackside.flat_state/1"


class FlatSiteState(BaseModel):
    """Normal-inverse-gamma posterior of every foot grating of a site.

    The service stores :meth:`to_json` after every passage and hands
    :meth:`from_json` of it to the next call, so the first train of the day is judged
    against limits learned from the previous ones.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    schema_: Literal["trackside.flat_state/1"] = Field(default=FLAT_STATE_SCHEMA, alias="schema")
    site: str
    layout_id: int
    passages: int = Field(default=0, ge=0, description="passages that have updated the state")
    posteriors: dict[str, GratingPosterior] = Field(default_factory=dict,
                                                    description="by grating id")

    def to_json(self) -> dict:
        """Plain JSON-able dict (floats round-trip exactly)."""
        return self.model_dump(mode="json", by_alias=True)

    @classmethod
    def from_json(cls, data: dict) -> FlatSiteState:
        """Validate a dict made by :meth:`to_json`; a bad field raises ``ValueError`` naming it."""
        try:
            return cls.model_validate(data)
        except ValidationError as err:
            raise ValueError(describe("flat site state", err)) from None
