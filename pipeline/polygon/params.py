"""Tunables of the polygon detector; recorded with every verdict."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, model_validator

from pipeline.polygon.calibration import LevelCalibration, builtin_calibration


class PolygonParams(BaseModel):
    """Every number the polygon detector decides with (thesis section 5.3, notes section 4)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    max_order: int = Field(40, ge=1, le=200, description="highest polygon order evaluated; orders 1..max_order")
    min_cycles_in_window: float = Field(
        2.0, gt=0, description="an order is judged only if the analysis window holds at least this many "
        "periods of its band's lower edge; lower orders cannot be told from the quasi-static pulse")
    max_band_fraction_of_rate: float = Field(
        0.4, gt=0, le=0.5, description="an order is judged on a group only if its band's upper edge is below "
        "this fraction of the group's sample rate (1 kHz web data cannot reach high orders at speed)")
    half_window_m: float = Field(
        1.25, gt=0.2, le=5.0, description="analysis window: this much travel either side of the wheel being "
        "over the grating, m; 1.25 m (half the bogie wheelbase) keeps the neighbouring axle's peak out")
    edge_taper_fraction: float = Field(
        0.0, ge=0, le=0.5, description="fraction of the window at each end that is cosine-tapered before the "
        "DFT (0 = rectangular, as in the thesis); the PI is corrected for the taper's power loss")
    neighbour_reach_m: float = Field(
        3.0, ge=0, description="axles within half_window_m + this distance of a wheel shape its window "
        "(the rail-foot bending influence line dies out within ~3 m); wheels share a round-wheel "
        "template only if such neighbours sit at the same distances")
    neighbour_tolerance_m: float = Field(0.15, gt=0, description="how far neighbour distances may differ "
                                         "for two wheels to share a template, m")
    neighbour_leak_energy_ratio: float = Field(
        40.0, gt=1, description="a detection is withdrawn when a wheel on the same rail within reach is "
        "detected at the same order with this many times its wheel-force excess energy (a polygon leaks "
        "~20 dB down into its bogie mate's force; thesis wheels 9 and 10, 8 dB apart, are both reported)")
    dft_pad: int = Field(8, ge=1, le=64, description="zero-padding factor of the DFT; an order band is narrower "
                         "than one bin of the unpadded window")
    rail_base_bay_m: tuple[float, float] | None = Field(
        None, description="sleeper bay [start, end] m whose foot gratings form the rail-base layout "
        "(thesis SBL1..5); None = the bay that holds the web rosettes")
    nominal_diameter_m: float = Field(0.92, gt=0.3, lt=1.6, description="wheel diameter used when neither "
                                      "the window, train.json nor the consist default gives one, m")
    consist_default_diameter_m: float | None = Field(
        None, gt=0.3, lt=1.6, description="the site's usual fleet wheel diameter, m (diameter_source "
        "'consist_default'); None = not configured")
    max_lost_fraction: float = Field(0.02, ge=0, le=1, description="a grating whose window lost more than this "
                                     "fraction of peaks is not used for that wheel")
    max_lost_run_s: float = Field(0.004, ge=0, description="a grating whose window has a run of lost peaks "
                                  "longer than this, s, is not used for that wheel (shorter runs are "
                                  "bridged by linear interpolation)")
    min_template_wheels: int = Field(4, ge=2, description="fewest wheels on one rail for a round-wheel "
                                     "template of a grating")
    min_reference_wheels: int = Field(8, ge=3, description="fewest wheels of the same train for a per-order "
                                      "reference of a grating when the site has no baseline for it")
    min_log_spread: float = Field(0.05, gt=0, description="floor of the robust spread (1.4826 MAD) of "
                                  "log10 PI of healthy wheels, decades; keeps z finite on quiet channels")
    z_threshold: float = Field(4.0, gt=0, description="evidence of the layout channels (rosette, vertical, "
                               "rail base; shown with the verdict, not deciding it): a (channel, order) is "
                               "flagged when log10 PI exceeds the healthy reference by this many robust spreads ...")
    ratio_threshold: float = Field(1.8, gt=1, description="... and PI is at least this multiple of the "
                                   "healthy median PI")
    order_tolerance: int = Field(1, ge=0, le=3, description="two wheels' detections within +-this many orders "
                                 "count as the same order (neighbour leak check)")
    grid_spacing_m: float = Field(0.01, gt=0, le=0.02, description="spacing of the wheel-position grid the "
                                  "windows are resampled on, m (order 40 of a 0.92 m wheel is 72 mm long)")
    force_fit_half_window_m: float = Field(
        1.0, gt=0.2, le=2.5, description="half window of the round-wheel fits of the foot gratings that feed "
        "the wheel-force channel, m (the outer gratings' windows must lie inside the wheel window)")
    force_reach_m: float = Field(0.5, gt=0.1, le=1.5, description="foot gratings within this distance of "
                                 "the wheel weigh into its force estimate, m (main lobe of the bending "
                                 "influence line; the bogie mate 2.5 m away stays out)")
    force_span_margin_m: float = Field(0.15, ge=0, le=0.5, description="the wheel force is estimated from "
                                       "this far before the first to this far past the last foot grating, m")
    force_min_weight_fraction: float = Field(
        0.15, gt=0, lt=1, description="where a wheel's grating weight falls below this fraction of its usual "
        "weight (lost gratings, the ends of the span), its force is not measured")
    force_min_coverage: float = Field(0.8, gt=0, le=1, description="fewest fraction of the span where the "
                                      "force is measured, else the wheel is not judged")
    min_level_db: float = Field(
        15.0, description="an order is a polygon when its calibrated roughness level reaches this, dB re 1 um "
        "RMS; healthy treads carry about -5..8 dB at orders >= 4 (thesis Fig. 4.5)")
    force_ratio_threshold: float = Field(3.0, gt=1, description="... and the wheel-force PI is at least this "
                                         "multiple of the healthy reference at that order")
    min_order_judged: int = Field(4, ge=1, description="lowest order judged for a polygon; a wheel is "
                                  "'judged' only if every order from this one to max_order could be judged "
                                  "(orders 1-3 are eccentricity and ovality, 10-20 dB on healthy wheels)")
    site_memory_wheels: int = Field(256, ge=1, description="weight cap of the site baseline, in wheels: older "
                                    "trains fade out as new ones arrive")
    speed_bin_ratio: float = Field(1.25, gt=1.01, description="site baselines are kept per speed bin; bin "
                                   "edges are powers of this ratio (km/h)")
    calibration: LevelCalibration = Field(default_factory=builtin_calibration,
                                          description="PI excess per micrometre RMS roughness vs speed and "
                                          "order, per channel class (level_db)")

    @model_validator(mode="after")
    def _check(self) -> PolygonParams:
        if self.rail_base_bay_m is not None and self.rail_base_bay_m[1] <= self.rail_base_bay_m[0]:
            raise ValueError("rail_base_bay_m: end must be greater than start")
        if self.min_order_judged > self.max_order:
            raise ValueError("min_order_judged must not exceed max_order")
        return self
