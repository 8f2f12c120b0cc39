"""Tuning of the trigger and segmentation, and the optional ``trackside.train/1`` facts.

Every threshold is a field of :class:`SegmentationParams` so a site can change it in its
configuration file; pydantic names the offending field when a value is invalid.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from schemas.validation import describe

TRAIN_SCHEMA = "trackside.train/1"


class SegmentationParams(BaseModel):
    """Parameters of :class:`~pipeline.segmentation.Segmenter` (units in the names)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    block_s: float = Field(default=0.01, gt=0, le=0.1,
                           description="internal block: every decision is taken per block of this "
                                       "length, aligned on absolute sample index")
    process_s: float = Field(default=0.1, ge=0, le=1,
                             description="a group is processed once this much unprocessed data has "
                                         "arrived; smaller batches are only copied into the ring "
                                         "(per-call overhead paid per 100 ms, not per 10 ms batch; "
                                         "windows come out up to this much later)")
    ring_s: float = Field(default=30.0, ge=5, description="raw data kept per group, s")
    reorder_s: float = Field(default=0.02, ge=0,
                             description="a block with missing samples waits this long for late "
                                         "batches before it is processed with NaN in the hole")
    clock_jump_tol_s: float = Field(default=0.005, gt=0,
                                    description="batch time stamps further than this from the "
                                                "sample clock count as a clock jump")
    restart_gap_s: float = Field(default=10.0, gt=0,
                                 description="a jump in sample index longer than this restarts "
                                             "the stream (open passage closed)")

    trigger_on_ue: float = Field(default=20.0, gt=0, description="passage starts above this")
    trigger_off_ue: float = Field(default=8.0, gt=0, description="quiet track is below this")
    trigger_rank: int = Field(default=3, ge=1,
                              description="activity = this-largest foot strain over the gratings, "
                                          "so one faulty grating can neither start nor hold a passage")
    pre_trigger_s: float = Field(default=1.0, ge=0.1, description="passage start before the trigger")
    post_margin_s: float = Field(default=1.0, ge=0, description="passage end after the last activity")
    end_gap_m: float = Field(default=25.0, gt=0,
                             description="quiet track this long at the train's speed ends a passage; "
                                         "longer than any axle gap inside a train (15.5 m in an EMU car)")
    quiet_min_s: float = Field(default=1.0, gt=0)
    quiet_max_s: float = Field(default=30.0, gt=0)
    max_passage_s: float = Field(default=600.0, gt=0,
                                 description="cap: a passage still open after this is closed and "
                                             "the unloaded baseline relearned")

    baseline_tau_s: float = Field(default=1.0, gt=0,
                                  description="time constant of the idle baseline the trigger uses")
    baseline_fit_s: float = Field(default=10.0, gt=0,
                                  description="quiet data before a passage start fitted with a line "
                                              "(offset + temperature drift) as the unloaded reading")
    anchor_clear_m: float = Field(default=3.0, gt=0,
                                  description="inside a passage, a grating with no axle closer than "
                                              "this reads its unloaded value (the foot influence "
                                              "line is below 1 % of its peak beyond 3 m); such "
                                              "stretches refit the drifting reference")
    refit_age_s: float = Field(default=5.0, gt=0,
                               description="the reference is refitted in the next axle gap once "
                                           "its newest quiet data is this old (drift <= ~0.5 ue/s)")

    detect_rate_hz: float = Field(default=1000.0, gt=0,
                                  description="block statistics, trigger and pulse finding look at "
                                              "every n-th sample so they see about this rate (a "
                                              "wheel bump lasts >= 10 ms even at 350 km/h); pulse "
                                              "times and windows use every sample")
    pulse_on_ue: float = Field(default=15.0, gt=0, description="a wheel pulse on one grating starts above")
    pulse_off_ue: float = Field(default=5.0, gt=0, description="... and ends below")
    pulse_min_samples: int = Field(default=3, ge=1, description="shorter pulses are read-out spikes")
    min_axle_gratings: int = Field(default=6, ge=3,
                                   description="an axle needs pulses on this many foot gratings")
    axle_split_m: float = Field(default=0.9, gt=0,
                                description="pulses further apart than this (at the train's speed) "
                                            "belong to different axles; half the shortest wheelbase")
    pulse_dip_m: float = Field(default=0.25, gt=0,
                               description="a pulse starting within this much travel after an axle's "
                                           "own pulse on the same grating ended (and within axle_split_m "
                                           "of its line) is that wheel's pulse split by a loss of contact "
                                           "(measured 0.01-0.05 m), not a new axle (>= ~1 m later)")
    finalize_m: float = Field(default=1.0, gt=0,
                              description="an axle is complete when it is this far past the array")
    min_speed_kmh: float = Field(default=1.0, gt=0, description="slower speed estimates are clipped")

    window_margin_m: float = Field(default=1.25, gt=0,
                                   description="wheel windows run from this far before the first "
                                               "grating to this far after the last one")
    max_window_s: float = Field(default=20.0, gt=0, description="longer windows are clipped")
    max_pending_windows: int = Field(default=512, ge=1)

    progress_s: float = Field(default=0.02, gt=0, le=1,
                              description="stream-time step of PassageProgress events while a passage "
                                          "is open (rounded to whole blocks, on the absolute sample grid)")
    progress_health_s: float = Field(default=1.0, gt=0, le=10,
                                     description="grating health in progress events is judged again "
                                                 "every this much stream time (whole progress steps)")
    max_speed_kmh: float = Field(default=400.0, gt=0,
                                 description="no train is faster: an axle not yet seen reaches the array "
                                             "middle no sooner than at this speed")
    speed_margin: float = Field(default=0.1, ge=0, lt=1,
                                description="an unseen axle of a train is at most this fraction faster "
                                            "than its last fitted axle (fits are within 1 %) ...")
    max_accel_mps2: float = Field(default=5.0, gt=0,
                                  description="... plus this acceleration since that axle (above any "
                                              "rail vehicle's 1.5 m/s2)")
    pulse_lag_m: float = Field(default=0.6, ge=0,
                               description="a wheel's pulse on a foot grating has ended once the wheel "
                                           "is this far past it (the influence line crosses zero at "
                                           "0.56 m; the next axle, >= 1.8 m behind, only pulls it lower)")

    bogie_tolerance: float = Field(default=0.15, gt=0, lt=1,
                                   description="axle gaps within this fraction of the shortest one "
                                               "are bogie wheelbases")
    dead_lost_fraction: float = Field(default=0.9, gt=0, le=1)
    stuck_pm: float = Field(default=0.05, ge=0,
                            description="a grating whose reading never varies more than this is stuck")
    degraded_lost_fraction: float = Field(default=0.05, ge=0, le=1,
                                          description="passage flagged when more foot samples are lost")

    @model_validator(mode="after")
    def _ordered(self) -> SegmentationParams:
        if self.trigger_off_ue >= self.trigger_on_ue:
            raise ValueError("trigger_off_ue must be below trigger_on_ue (hysteresis)")
        if self.pulse_off_ue >= self.pulse_on_ue:
            raise ValueError("pulse_off_ue must be below pulse_on_ue (hysteresis)")
        if self.quiet_max_s < self.quiet_min_s:
            raise ValueError("quiet_max_s must be >= quiet_min_s")
        if self.ring_s < 2 * self.pre_trigger_s + self.reorder_s:
            raise ValueError("ring_s is too short for the pre-trigger margin")
        return self


class TrainInfo(BaseModel):
    """Facts from ``train.json`` (`trackside.train/1`); every field optional."""

    model_config = ConfigDict(extra="ignore", frozen=True, populate_by_name=True)

    schema_: Literal["trackside.train/1"] = Field(default=TRAIN_SCHEMA, alias="schema")
    train_id: str | None = None
    wheel_diameter_m: float | None = Field(default=None, gt=0.3, lt=1.6)
    axles_per_vehicle: int | None = Field(default=None, ge=1, le=12)


def parse_train(train: dict | None) -> TrainInfo | None:
    """Validate a ``trackside.train/1`` dict; raise ValueError naming the field."""
    if train is None:
        return None
    if not isinstance(train, dict):
        raise ValueError(f"train must be a trackside.train/1 dict, got {type(train).__name__}")
    try:
        return TrainInfo.model_validate(train)
    except ValidationError as err:
        raise ValueError(describe("train", err)) from None
