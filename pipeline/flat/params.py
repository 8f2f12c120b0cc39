"""Tunables of the wheel-flat detector, recorded with every verdict."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, model_validator


# depth model terms added after the first calibrations (off in configurations without them)
LATER_DEPTH_TERMS = frozenset({"depth_frequency_coefficients", "depth_slope_frequency_coefficients",
                               "depth_sleeper_coefficient"})
# Terms of the log depth model, in the order of depth_fresh/rounded_coefficients (A* the anomaly at
# the impact point, v speed m/s, P/P_ref load, f and g the impact pulse's and its slope's RMS
# frequencies over f_ref, x_s the impact's distance to the nearest sleeper, p the sleeper pitch)
DEPTH_TERMS = ("1", "ln A*", "(ln A*)^2", "ln v", "(ln v)^2", "(ln v)^3", "ln P", "ln P ln v",
               "ln f", "ln f ln v", "ln f (ln v)^2", "ln g", "ln g ln v", "cos 2 pi x_s/p")
# Terms of the logistic model of a flat's kind, in the order of depth_kind_weights
KIND_TERMS = ("1", "ln f", "ln g", "ln v", "ln P", "ln A*", "ln f ln v", "ln g ln v", "ln f ln P", "ln g ln P",
              "ln A* ln v", "(ln v)^2", "ln f (ln v)^2", "ln g (ln v)^2")


class FlatParams(BaseModel):
    """Every tunable of :func:`pipeline.flat.detect_flats`; JSON-serialisable.

    Lengths along the rail are in metres; the detector turns them into samples with the
    wheel's own speed, so one parameter set holds from 10 to 50 km/h and beyond.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    cutoff_wavelength_m: float = Field(
        default=0.25, gt=0.02, le=2.0,
        description="rail wavelength (m) at which the repeated Savitzky-Golay high-pass has half "
                    "gain; the number of passes m follows from the wheel speed and sample rate "
                    "(m ~ (rate / speed)^4), so the cut-off stays at the same place along the rail")
    own_zone_m: float = Field(
        default=0.45, gt=0.05, lt=1.2,
        description="a grating's samples are judged for a wheel only while that wheel is within "
                    "this distance (m) of the grating; below half the shortest axle spacing "
                    "(2.5 m bogie) so an anomaly is never charged to the neighbouring wheel")
    min_speed_kmh: float = Field(
        default=3.0, gt=0,
        description="wheels slower than this are not judged (insufficient data): a flat barely "
                    "loads the rail at walking pace and the high-pass would need ~1e12 passes")
    nominal_wheel_diameter_m: float = Field(
        default=0.92, gt=0.3, lt=1.5,
        description="rolling diameter (m) used when the window header has none")
    unknown_diameter_range_m: tuple[float, float] = Field(
        default=(0.80, 0.96),
        description="rolling diameters (m) a wheel may have when the window header gives none "
                    "(worn freight and metro 0.84 m to new EMU 0.92 m wheels); another wheel's "
                    "defect is taken to strike the rail outside the array anywhere in the span "
                    "of whole revolutions this range allows, so its ringing is not charged to "
                    "the bogie neighbour")
    min_gratings: int = Field(
        default=3, ge=2, description="gratings that must be anomalous together to confirm a hit")
    outlier_proximity_fraction: float = Field(
        default=0.6, gt=0, lt=1,
        description="a dataset whose mean PDF-overlap proximity to the passage's other datasets "
                    "on that grating is below this fraction of the median is an outlier and does "
                    "not update the posterior")
    prior_max_samples: float = Field(
        default=200_000, gt=0,
        description="carried-over posterior counts as at most this many samples when a new "
                    "passage starts, so the limits follow slow changes at the site")
    anomaly_neighbourhood_s: float = Field(
        default=0.001, ge=0,
        description="half-width (s) of the neighbourhood added to every exceedance; a flat's "
                    "anomaly is long at low speed by itself, so this only bridges single samples")
    hit_merge_m: float = Field(
        default=0.06, ge=0,
        description="confirmed stretches closer than this rolled distance (m) are one hit: the "
                    "impacts at the two edges of one flat; the hit is placed by each grating's "
                    "RMS over this much rolling around its excitation time")
    side_lobe_m: float = Field(
        default=0.35, ge=0,
        description="a hit on the same wheel within this rolled distance (m) of a stronger one "
                    "is that hit's side lobe or ringing when weaker than side_lobe_ratio of it; "
                    "the high-pass leaves lobes about one cut-off wavelength before and after "
                    "a big hit")
    side_lobe_min_s: float = Field(
        default=0.025, ge=0,
        description="the side-lobe reach is at least this long (s): above ~60 km/h the rail's "
                    "ringing after a big impact outlasts side_lobe_m of rolling; 0.02 s let one "
                    "ring 21 ms after a 75 ue impact at 110 km/h through (bench/flat_reach.py, "
                    "random seed 1), 0.025 s changes nothing else")
    side_lobe_ratio: float = Field(
        default=0.5, gt=0, le=1, description="see side_lobe_m")
    hit_merge_min_s: float = Field(default=0.003, ge=0, description="lower bound (s) of that gap")
    revolution_tolerance_m: float = Field(
        default=0.15, gt=0,
        description="hits whose rolled distance differs from a whole number of circumferences "
                    "by at most this much (m) are one defect; covers worn-wheel diameters")
    ideal_reference_load_kN: float = Field(
        default=70.0, gt=0,
        description="a passage's fused ideal response counts, in the site's learned ideal, as its "
                    "rail's loaded wheels x (their median static load / this)^2: the ideal is a "
                    "residual per kN, whose noise falls with the load, so 60 empty-wagon wheels at "
                    "22 kN count as 6 and cannot spoil the template of a 110 kN loaded wagon")
    ideal_memory_wheels: float = Field(
        default=1000.0, gt=0,
        description="the site's learned ideal is the weighted running mean of the passages' "
                    "fused medians until it holds this many reference wheels, then keeps this "
                    "weight: one odd passage (many flat wheels, a mis-timed train) moves it by "
                    "at most its share, and slow changes at the site are still followed")
    ideal_min_wheels: float = Field(
        default=50.0, gt=0,
        description="a grating is judged early (on the site's learning) only once its learned "
                    "ideal holds this many reference wheels: its noise is then ~1/7 of one wheel's")
    min_wheels_for_ideal: int = Field(
        default=3, ge=2,
        description="wheels on a rail needed to fuse the ideal round-wheel response; with fewer "
                    "the high-pass residual is judged without it")
    hit_location_tolerance_m: float = Field(
        default=0.15, gt=0,
        description="a hit belongs to the wheel only if its strongest grating is within this "
                    "distance (m) of the wheel at the hit time (one grating pitch); an impact of "
                    "another wheel ringing through the rail peaks elsewhere (see "
                    "location_peak_fraction)")
    location_peak_fraction: float = Field(
        default=0.95, gt=0, le=1,
        description="the hit's place is the grating nearest the wheel among those whose RMS "
                    "strain over the hit is at least this fraction of the largest (the name is "
                    "kept for recorded configurations; the largest sample was used before, and "
                    "above ~100 km/h the rail's 1-2.5 kHz ringing puts it on a grating 0.4 m "
                    "away by chance); the two gratings either side of an impact come within a "
                    "few per cent of each other")
    min_peak_over_limit: float = Field(
        default=2.0, ge=1,
        description="a hit's strongest excursion must exceed this multiple of its grating's "
                    "Chauvenet half-width; noise that just grazes the limits on three gratings "
                    "at once is not an impact")
    min_neighbour_fraction: float = Field(
        default=0.23, ge=0, lt=1,
        description="a hit is one grating disturbed, not an impact, when neither grating adjacent to its "
                    "strongest has this fraction of its impact RMS; judged only if both are usable "
                    "(tests/pipeline/test_flat_neighbour_fraction.py: real flats >= 0.47, half of it)")
    min_peak_over_background: float = Field(
        default=3.0, ge=1,
        description="a hit's strongest excursion must exceed this multiple of the wheel's "
                    "periodic background (pipeline.flat.background: the median over the wheel's "
                    "path of its largest anomaly across gratings); a polygon's periodic force "
                    "keeps the anomaly up all along the path, and the demo's 26 dB order-20 "
                    "polygon's one merged 'hit' peaked at 1.9-2.5x it (20-80 km/h), while the "
                    "random benchmark's flats peaked at >= 5.4x theirs (seed 2; a round wheel's "
                    "background is ~0.9 ue, noise)")
    opposite_coincidence_m: float = Field(
        default=0.1, gt=0,
        description="hits on different wheels closer than this rolled distance (m) are one "
                    "impact")
    opposite_ratio: float = Field(
        default=0.6, gt=0, le=1,
        description="of coincident hits on the two rails (the axle-mate), one whose peak anomaly "
                    "is below this fraction of the other's is that impact's echo and not a defect "
                    "of its own wheel")
    cross_ringing_ratio: float = Field(
        default=0.3, gt=0, le=1,
        description="a hit coinciding with a hit of another axle on the other rail, or with "
                    "another axle's defect on the other rail striking outside the array, is that "
                    "impact's echo or ringing only when weaker than this fraction of it: the impact "
                    "reaches this rail through its axle-mate (~30 % of the force) ringing along the "
                    "rail (<= ~80 %), so a hit stronger than that is this wheel's own")
    echo_reach_m: float = Field(
        default=2.6, gt=0,
        description="farthest distance (m) along the rail between two wheels for a hit of one to "
                    "be taken as the echo of a coincident hit of the other: the bending wave along "
                    "the soft-padded rail keeps 0.4-0.65 of an impact 0.45-2.5 m away, so the "
                    "axle-mate (0 m) and the bogie neighbour (1.83-2.5 m wheelbase, 2.47 m across "
                    "freight wagons) echo it; 2.6 m is the smallest that keeps bench/flat_reach.py "
                    "at its 3.9 m (geometric bound) figures, 2.0 m lets 32 echoes through in blind "
                    "test I")
    ringing_reach_m: float = Field(
        default=2.6, gt=0,
        description="farthest distance (m) along the rail between a wheel whose detected defect "
                    "strikes the rail outside the array and another wheel on whose gratings that "
                    "strike's ringing can still pass for a hit; which revolutions can strike this "
                    "close follows from it (pipeline.flat.detector.ringing_turns: 2 at 2.6 m).  "
                    "2.6 m (the bogie wheelbase plus margin) keeps blind test I at 0 FP / 0 FN and the "
                    "random benchmark's figures of any reach up to 4 m (bench/flat_reach.py); 2.5 m "
                    "lets the bogie neighbour's ringing through (54 FP)")
    ringing_ratio: float = Field(
        default=1.0, gt=0,
        description="a hit on one wheel at the moment another wheel of the same rail has a "
                    "stronger hit, or another wheel's detected defect strikes the rail again "
                    "outside the array (whole revolutions before or after its observed hit), "
                    "is that impact ringing through the rail unless its peak exceeds this "
                    "multiple of the other's; the simulated rail carries an impact metres away "
                    "at up to ~80 % of its strength")
    max_lost_fraction: float = Field(
        default=0.3, ge=0, lt=1,
        description="a grating that lost more than this fraction of its samples near the wheel "
                    "is not used for that wheel")
    influence_peak_ue_per_kN: list[tuple[float, float]] = Field(
        default=[(0.0, 1.749), (0.15, 2.035), (0.30, 2.139)],
        description="foot strain (microstrain) per kN of a lone wheel load within 1 cm of the "
                    "grating (the crossing load's mean), against the grating's distance (m) from "
                    "the nearest sleeper; the simulator's rail model (interrogator_sim.influence). "
                    "The table once fitted to crossings (1.721, 1.995, 2.095) held an EMU's bogie "
                    "mate 2.5 m away (-1.9 %) and read freight wheels (1.83 m) 9 % light")
    neighbour_influence_ratio: list[tuple[float, float]] = Field(
        default=[(0.5, 0.0519), (0.75, -0.1406), (1.0, -0.2125), (1.25, -0.2118), (1.5, -0.1754),
                 (1.75, -0.1271), (2.0, -0.0813), (2.25, -0.0446), (2.5, -0.0186), (2.75, -0.0025),
                 (3.0, 0.006)],
        description="foot strain at a grating from a wheel load at this distance (m) along the rail, "
                    "over that of the same load at the grating (influence_peak_ue_per_kN), mean "
                    "over the array's gratings of the simulator's rail model: the rail's hogging "
                    "moment beyond ~0.6 m makes a bogie mate 1.83 m away take 11 % off a wheel's "
                    "crossing strain.  Zero beyond the last distance (|ratio| < 1 % past 2.7 m); "
                    "empty: no neighbour taken off (a configuration recorded before it)")
    depth_coefficients: tuple[float, float, float] = Field(
        default=(6.6007, 0.0097, -11.596),
        description="linear terms (c0, c1, c2) of the log depth model ln d_mm = c0 + c1 ln A* "
                    "+ q1 (ln A*)^2 + c2 ln v + q2 (ln v)^2 + q3 (ln v)^3 (+ the load terms), A* = the hit's "
                    "anomaly at the impact point (microstrain), v in m/s; fitted by "
                    "bench/flat_calibrate.py")
    depth_quadratic_coefficients: tuple[float, float] = Field(
        default=(0.1321, 4.0282),
        description="(q1, q2) of the log depth model: curvature in ln A* (contact loss over "
                    "deep flats saturates the impact) and in ln v; fitted by bench/flat_calibrate.py")
    depth_speed_cubic_coefficient: float = Field(
        default=-0.4628,
        description="q3 of the log depth model: the impact of a flat rises, falls and rises again "
                    "with speed (contact loss, then the P2 resonance: seed notes), the lowest "
                    "polynomial in ln v with that shape is a cubic; fitted by bench/flat_calibrate.py")
    depth_speed_range_kmh: tuple[float, float] = Field(
        default=(10.0, 120.0),
        description="speeds (km/h) the depth model was calibrated over; a wheel outside is "
                    "estimated with the relation at the nearer end (the cubic in ln v must not "
                    "be extrapolated)")
    depth_load_exponent: float = Field(
        default=0.2891,
        description="c3 of the log depth model: + c3 ln(P / depth_reference_load_kN), P the "
                    "wheel's static load (kN); a lighter wheel strikes with less force for the "
                    "same flat; fitted by bench/flat_calibrate.py")
    depth_load_speed_coefficient: float = Field(
        default=-0.2166,
        description="c4 of the log depth model: + c4 ln(P / depth_reference_load_kN) ln v: a "
                    "lighter wheel loses contact over a flat at a lower speed, so the speed term "
                    "depends on the load; fitted by bench/flat_calibrate.py")
    depth_frequency_coefficients: tuple[float, float, float] = Field(
        default=(2.9834, -2.4339, 0.3659),
        description="(f0, f1, f2) of the log depth model's sharpness term + (f0 + f1 ln v + f2 (ln v)^2) "
                    "ln(f / depth_reference_impact_hz), f the RMS frequency of the impact pulse on the "
                    "hit's strongest grating (pipeline.flat.estimates.hit_impact_frequencies_hz): a "
                    "rounded flat strikes more smoothly than a fresh one of the same depth; fitted by "
                    "bench/flat_calibrate.py")
    depth_slope_frequency_coefficients: tuple[float, float] = Field(
        default=(-0.8947, 0.6411),
        description="(g0, g1) of the log depth model's edge term + (g0 + g1 ln v) ln(g / "
                    "depth_reference_impact_hz), g the RMS frequency of the impact pulse's slope (its "
                    "first difference): above the pulse's own frequency when a sharp edge rides on it; "
                    "fitted by bench/flat_calibrate.py")
    depth_reference_impact_hz: float = Field(
        default=1000.0, gt=0,
        description="impact pulse (and slope) frequency (Hz) at which the sharpness terms vanish; "
                    "taken when a hit's frequency cannot be measured")
    impact_frequency_reach_m: float = Field(
        default=0.15, gt=0,
        description="half-width (m of rolling) of the strain around a hit's excitation time whose RMS "
                    "frequency measures the impact's sharpness (one grating pitch)")
    depth_sleeper_coefficient: float = Field(
        default=0.0946,
        description="s of the log depth model's support term + s cos(2 pi x_s / p), x_s the impact's "
                    "distance from the nearest sleeper, p the sleeper pitch (+1 over a sleeper, -1 "
                    "mid-span, 0 when the sleepers are not known); fitted by bench/flat_calibrate.py")
    depth_decay_per_m: float = Field(
        default=1.33, gt=0,
        description="beta (1/m) of the foot strain's decay away from an impact, exp(-beta r)"
                    "(cos beta r - sin beta r): 0.64 at the 0.15 m pitch, as the simulated rail "
                    "(tests/sim/test_physics.py); used to carry the gratings' anomalies to the "
                    "impact point")
    depth_fit_reach_m: float = Field(
        default=0.16, gt=0,
        description="gratings of a hit within this distance (m) of the impact enter the fit of "
                    "its amplitude at the impact point (one pitch: the two bracketing gratings "
                    "and the one under it)")
    depth_reference_load_kN: float = Field(
        default=68.68, gt=0,
        description="reference wheel load (kN) of the depth model, on the scale of the load the "
                    "gratings see (PreparedWheel.seen_load_kN, neighbours' share in); 70 kN when "
                    "fitted with the influence table of before (1.721, 1.995, 2.095 ue/kN), "
                    "x 0.981 (that table over this one, the array's mix of sleeper offsets) so "
                    "the depth relation sees the load it was fitted to")
    depth_kind_weights: tuple[float, ...] = Field(
        default=(-95.6630, -55.3392, 38.8418, 57.2888, 1.8233, -7.8733, 28.5544, -36.2698, 2.2495, -4.7044, 1.6586,
                 -7.6938, -3.9108, 4.9638),
        description="weights w of the logistic model of a hit's kind, P(rounded) = 1 / (1 + exp(-w . t)), "
                    "t the KIND_TERMS of pipeline.flat.params (logs as in the depth model): a rounded flat "
                    "(a smooth dip) strikes in a longer, smoother pulse than a fresh one (an edged chord) "
                    "of the same depth.  The kind picks depth_fresh_coefficients or "
                    "depth_rounded_coefficients and the length formula; fitted by "
                    "bench/flat_calibrate.py.  Empty: the kind is not told, the pooled relation above "
                    "holds for both (and a configuration recorded before it keeps it so)")
    depth_fresh_coefficients: tuple[float, ...] = Field(
        default=(-1.9028, 0.5569, 0.0575, -3.7009, 1.1305, -0.0964, 0.2780, -0.2427, 0.8195, -0.9810, 0.0952,
                 -0.0250, 0.1659, 0.0965),
        description="the log depth model fitted on fresh flats alone, one coefficient per DEPTH_TERMS "
                    "of pipeline.flat.params; used for a hit the kind model calls fresh")
    depth_rounded_coefficients: tuple[float, ...] = Field(
        default=(-2.1884, 0.0757, 0.1021, -2.4036, 0.7636, -0.0766, 0.1925, -0.1521, -0.1848, 0.2077, -0.2124,
                 -0.6290, 0.4523, 0.0778),
        description="the log depth model fitted on rounded flats alone, one coefficient per DEPTH_TERMS "
                    "of pipeline.flat.params; used for a hit the kind model calls rounded")
    impact_coefficients: tuple[float, float] = Field(
        default=(-0.188, 0.905),
        description="impact force increment model: P_max - P_static = k0 + k1 A (kN, A in "
                    "microstrain); fitted by bench/flat_calibrate.py")

    @property
    def depth_pooled_coefficients(self) -> tuple[float, ...]:
        """The pooled log depth model as one coefficient per DEPTH_TERMS."""
        c0, c1, c2 = self.depth_coefficients
        q1, q2 = self.depth_quadratic_coefficients
        return (c0, c1, q1, c2, q2, self.depth_speed_cubic_coefficient, self.depth_load_exponent,
                self.depth_load_speed_coefficient, *self.depth_frequency_coefficients,
                *self.depth_slope_frequency_coefficients, self.depth_sleeper_coefficient)

    @model_validator(mode="before")
    @classmethod
    def _depth_relation_of_its_time(cls, data):
        """A configuration that names the depth coefficients but none of the sharpness and
        support terms was fitted (and recorded, before those terms existed) without them:
        those terms stay off for it, so a replay of an older recording estimates the depth
        it was given, instead of mixing its coefficients with the new terms' defaults."""
        if isinstance(data, dict) and "depth_coefficients" in data and not LATER_DEPTH_TERMS & data.keys():
            data = {**data, "depth_frequency_coefficients": (0.0, 0.0, 0.0),
                    "depth_slope_frequency_coefficients": (0.0, 0.0), "depth_sleeper_coefficient": 0.0}
        # and one recorded before the kind model used the pooled relation for both kinds
        if isinstance(data, dict) and "depth_coefficients" in data and "depth_kind_weights" not in data:
            data = {**data, "depth_kind_weights": ()}
        # Likewise an influence table recorded before the neighbour correction held the bogie
        # mate's share in it: its static loads are those it gave.
        if isinstance(data, dict) and "influence_peak_ue_per_kN" in data and "neighbour_influence_ratio" not in data:
            data = {**data, "neighbour_influence_ratio": []}
        return data

    @model_validator(mode="after")
    def _influence_table(self) -> FlatParams:
        slowest, fastest = self.depth_speed_range_kmh
        if not 0 < slowest < fastest:
            raise ValueError("depth_speed_range_kmh: need 0 < low < high (km/h)")
        if self.depth_kind_weights:
            for name in ("depth_kind_weights", "depth_fresh_coefficients", "depth_rounded_coefficients"):
                terms = KIND_TERMS if name == "depth_kind_weights" else DEPTH_TERMS
                if len(getattr(self, name)) != len(terms):
                    raise ValueError(f"{name}: need {len(terms)} values (one per term), got "
                                     f"{len(getattr(self, name))}")
        low, high = self.unknown_diameter_range_m
        if not 0.3 < low <= high < 1.5:
            raise ValueError("unknown_diameter_range_m: need 0.3 < low <= high < 1.5 (m)")
        offsets = [o for o, _ in self.influence_peak_ue_per_kN]
        if len(offsets) < 1 or any(b <= a for a, b in zip(offsets, offsets[1:])):
            raise ValueError("influence_peak_ue_per_kN: offsets must be strictly increasing")
        if any(v <= 0 for _, v in self.influence_peak_ue_per_kN):
            raise ValueError("influence_peak_ue_per_kN: strain per kN must be > 0")
        distances = [d for d, _ in self.neighbour_influence_ratio]
        if distances[:1] and distances[0] <= 0 or any(b <= a for a, b in zip(distances, distances[1:])):
            raise ValueError("neighbour_influence_ratio: distances must be > 0 and strictly increasing")
        if any(not -1 < r < 1 for _, r in self.neighbour_influence_ratio):
            raise ValueError("neighbour_influence_ratio: ratios must lie in (-1, 1)")
        return self
