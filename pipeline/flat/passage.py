"""Flat detection of one passage as its messages arrive: early verdicts per axle.

:class:`FlatPassage` takes the passage's wheel windows and the segmenter's
:class:`~schemas.messages.PassageProgress` messages in any interleaving and judges an axle
(both wheels) as soon as every wheel that can change its verdict is known;
:func:`detect_flats` is the same class fed all windows and finished, so batch and streaming
verdicts are one code path.

Early judgement (``judged_on: site``) uses what the site learned from earlier passages:
each grating's posterior (:class:`FlatSiteState.posteriors`) and ideal round-wheel response
(:class:`FlatSiteState.ideals`, once it holds ``ideal_min_wheels`` reference wheels).  A
wheel whose rail lacks them for ``min_gratings`` of its usable gratings (the first trains at
a new site, a state from before the ideal was learned)
is judged at passage end as before (``judged_on: passage``): ideal fused over the passage's
wheels, posterior updated with the passage's inliers.  Either way the passage's inliers
update the posterior and its fused ideal is blended into the site's at :meth:`finish`.

Release rule, by message content only (never arrival time), axles in index order:

1. axle k is *known* at the first progress message (by ``t_known_s``) with
   ``t_known_s >= t_mid_k`` (its window headers' ``t_center_s``); that message's
   ``sensor_health`` is the health used for the axle's wheels;
2. its wheels are judged alone (steps 1-4 and the side lobes; no other wheel can add a
   hit, only reject one), so an axle with no surviving hit on either wheel is released,
   even while an earlier axle still waits for its context;
3. otherwise other wheels' hits may reject its hits (echoes, ringing).  The farthest such
   wheel behind it is ``context_m`` away (:func:`context_distance_m`); the axle is released
   at the first progress message with ``t_known_s >= t_mid_k + context_m / v_k`` once the
   windows of all its ``axles_published`` axles have arrived.  Its context is every axle
   within ``context_m / v_k`` of it: earlier ones with their final decisions, later ones
   judged alone;
4. an axle that is not site-ready, or whose context holds a wheel that is not (or an earlier
   axle judged at the end), is judged at :meth:`finish` with the passage's estimates.

At :meth:`finish` the passage record acts as a last progress message (everything known,
its ``sensor_health``).  Progress messages are taken in ``t_known_s`` order; one that
arrives after a later one still counts, but an axle already released stays as released.
"""

from __future__ import annotations

import bisect
import copy
import warnings

import numpy as np

from schemas.layout import Layout
from schemas.messages import PassageProgress, PassageRecord, PassageStarted, WheelWindow

from pipeline.flat.detector import (FlatWheelResult, Judged, datasets_by_grating, judge_wheels, mark_echoes,
                                    mark_ringing, mark_side_lobes, unusable_gratings, update_posteriors,
                                    wheel_result)
from pipeline.flat.normalise import (blended_ideals, fuse_ideal_responses, normalised_strains, passage_ideal_weight,
                                     site_ideal_responses)
from pipeline.flat.params import FlatParams
from pipeline.flat.state import FlatSiteState
from pipeline.flat.wheel import PreparedWheel, prepare_wheels

WheelKey = tuple[int, str]
SIDES = ("left", "right")


def context_distance_m(params: FlatParams) -> float:
    """Farthest distance (m) behind a wheel at which another wheel can reject its hits.

    The echo check looks only at wheels within ``echo_reach_m`` of the wheel, the ringing
    check only at wheels within ``ringing_reach_m``, both measured as
    :func:`pipeline.flat.detector.wheel_spacing_m` from the axles' window headers, as the
    context is taken.  So

        context = max(echo_reach, ringing_reach)

    holds for any wheel diameter; which revolutions of a defect can ring that far follows
    from the reach (:func:`pipeline.flat.detector.ringing_turns`).
    """
    return float(max(params.echo_reach_m, params.ringing_reach_m))


def _fresh(judged: Judged) -> Judged:
    """A copy whose rejections can be marked without touching the original."""
    fresh = copy.copy(judged)  # dataclasses.replace re-runs __init__: 4x slower
    fresh.rejected = dict(judged.rejected)
    return fresh


def _half_array_m(layout: Layout) -> float:
    """Half the longest rail's foot-array length (m)."""
    spans = []
    for rail in ("north", "south"):
        x = [s.x_m for s in layout.sensors if s.rail == rail and s.mount == "foot"]
        if x:
            spans.append(0.5 * (max(x) - min(x)))
    return max(spans, default=0.0)


class FlatPassage:
    """Streaming flat detector of one passage (see the module docstring for the release rule).

    Parameters
    ----------
    layout : Layout
    started : PassageStarted
        The passage; windows and progress of other passages are refused.
    params : FlatParams
    state : FlatSiteState or None
        What the site learned from earlier passages; None starts from scratch (everything
        is then judged at :meth:`finish`).
    """

    def __init__(self, layout: Layout, started: PassageStarted, params: FlatParams,
                 state: FlatSiteState | None):
        self.layout = layout
        self.passage_id = started.passage_id
        self.params = params
        layout_id = layout.layout_id()
        if started.layout_id != layout_id:
            raise ValueError(f"passage {started.passage_id} was made against layout {started.layout_id}, "
                             f"not this layout ({layout_id})")
        if state is None:
            state = FlatSiteState(site=layout.site, layout_id=layout_id)
        elif state.layout_id != layout_id:
            warnings.warn(f"flat site state belongs to layout {state.layout_id}, not {layout_id}; "
                          "starting from scratch", stacklevel=2)
            state = FlatSiteState(site=layout.site, layout_id=layout_id)
        self.state = state
        self.context_m = context_distance_m(params)
        self._half_array_m = _half_array_m(layout)
        self._site_ideal = site_ideal_responses(state, params.own_zone_m)
        self._site_posteriors = {g: p for g, p in state.posteriors.items()
                                 if p.is_informative and g in state.ideals
                                 and state.ideals[g].weight >= params.ideal_min_wheels and g in self._site_ideal}
        self._windows: dict[WheelKey, WheelWindow] = {}
        self._axle_keys: dict[int, list[WheelKey]] = {}  # an axle's wheels with a window, sides in order
        self._progress: list[PassageProgress] = []  # sorted by t_known_s
        self._known_times: list[float] = []  # their t_known_s
        self._final: PassageProgress | None = None  # the passage record, at finish
        self._wheels: dict[WheelKey, PreparedWheel] = {}
        self._normalised: dict[WheelKey, np.ndarray] = {}
        self._alone: dict[WheelKey, Judged | None] = {}  # judged alone on the site's learning; None: not site-ready
        self._decided: dict[WheelKey, Judged] = {}
        self._results: dict[WheelKey, FlatWheelResult] = {}
        self._at_finish: set[int] = set()  # axles judged with the passage's estimates
        self._timings: dict[int, tuple[float, float]] = {}  # axle: its timing from the windows seen
        self._next_axle = 1
        self._finished = False

    # ------------------------------------------------------------------ input
    def add_window(self, window: WheelWindow) -> dict[WheelKey, FlatWheelResult]:
        """Take one wheel window; returns the wheels whose verdicts this released."""
        self._check_open()
        key = (window.header.axle_index, window.header.side)
        if window.header.passage_id != self.passage_id:
            raise ValueError(f"window of axle {key[0]} {key[1]} belongs to passage "
                             f"{window.header.passage_id}, not {self.passage_id}")
        if key in self._windows:
            raise ValueError(f"two windows for axle {key[0]} {key[1]}")
        self._windows[key] = window
        self._axle_keys[key[0]] = [(key[0], s) for s in SIDES if (key[0], s) in self._windows]
        self._timings.pop(key[0], None)  # the axle's timing takes this window's header into account
        return self._release()

    def add_progress(self, progress: PassageProgress) -> dict[WheelKey, FlatWheelResult]:
        """Take one progress message; returns the wheels whose verdicts this released."""
        self._check_open()
        if progress.passage_id != self.passage_id:
            raise ValueError(f"progress of passage {progress.passage_id} given to passage {self.passage_id}")
        at = bisect.bisect_right(self._known_times, progress.t_known_s)
        self._progress.insert(at, progress)
        self._known_times.insert(at, progress.t_known_s)
        return self._release()

    def finish(self, passage: PassageRecord) -> tuple[dict[WheelKey, FlatWheelResult], FlatSiteState]:
        """Judge what is left and learn from the passage.

        Returns
        -------
        results : dict of (axle_index, side) to FlatWheelResult
            Every wheel, sorted; those released early are returned unchanged.
        new_state : FlatSiteState
            Posteriors updated with the passage's inlier datasets, ideals blended with its
            fused ideal response.
        """
        self._check_open()
        if passage.passage_id != self.passage_id:
            raise ValueError(f"passage record {passage.passage_id} given to passage {self.passage_id}")
        if passage.layout_id != self.layout.layout_id():
            raise ValueError(f"passage {passage.passage_id} was made against layout {passage.layout_id}, "
                             f"not this layout ({self.layout.layout_id()})")
        self._final = PassageProgress(passage_id=passage.passage_id, site=passage.site,
                                      layout_id=passage.layout_id, t_known_s=float("inf"),
                                      axles_published=passage.axle_count, direction=passage.direction,
                                      sensor_health=passage.sensor_health)
        self._release()
        self._finished = True
        params = self.params
        passage_ideal: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        ideal_weights: dict[str, float] = {}
        late = sorted(k for k in self._wheels if k[0] in self._at_finish)
        for rail in ("north", "south"):
            on_rail = [self._wheels[k] for k in sorted(self._wheels) if self._wheels[k].rail == rail]
            if len(on_rail) < params.min_wheels_for_ideal:
                ideal = {}
                if on_rail:
                    warnings.warn(f"only {len(on_rail)} wheels on the {rail} rail: no ideal round-wheel "
                                  "response fused from this passage", stacklevel=2)
            else:
                ideal = fuse_ideal_responses(on_rail, params.own_zone_m, params.min_wheels_for_ideal)
            passage_ideal.update(ideal)
            weight = passage_ideal_weight(on_rail, params.ideal_reference_load_kN)
            ideal_weights.update(dict.fromkeys(ideal, weight))
            judged_late = [w for w in on_rail if w.key in late]
            for w, y in zip(judged_late, normalised_strains(judged_late, ideal, params.own_zone_m)):
                self._normalised[w.key] = y
        # Wheels judged early on the site's learning were summed then; the late ones' strain is new.
        known = {k: j.moments for k, j in self._alone.items() if j is not None and j.moments is not None
                 and k not in late}
        posteriors, outliers = update_posteriors(datasets_by_grating(self._normalised, self._wheels, known),
                                                 self.state, params)
        judged = dict(self._decided)
        for key, late_judged in zip(late, judge_wheels([self._wheels[k] for k in late],
                                                        [self._normalised[k] for k in late], posteriors, params)):
            mark_side_lobes(late_judged, params)
            judged[key] = late_judged
        self._mark_context(judged, set(late))
        for key in late:
            self._results[key] = self._result(judged[key], outliers, "passage: ideal fused over this "
                                              "passage's wheels, posterior updated with its inliers")
        half_length_m, ideals = blended_ideals(self.state, self._site_ideal, passage_ideal, ideal_weights,
                                               params.own_zone_m, params.ideal_memory_wheels)
        new_state = FlatSiteState(site=self.state.site, layout_id=self.state.layout_id,
                                  passages=self.state.passages + 1, posteriors=dict(sorted(posteriors.items())),
                                  ideal_half_length_m=half_length_m, ideal_step_m=self.state.ideal_step_m,
                                  ideals=dict(sorted(ideals.items())))
        return dict(sorted(self._results.items())), new_state

    # ------------------------------------------------------------------ release
    def _check_open(self) -> None:
        if self._finished:
            raise ValueError(f"passage {self.passage_id} is finished")

    def _known_at(self, t_s: float) -> PassageProgress | None:
        """The first progress message (by t_known_s) that knows every axle up to ``t_s``."""
        i = bisect.bisect_left(self._known_times, t_s)
        return self._progress[i] if i < len(self._progress) else self._final

    def _keys_of(self, axle: int) -> list[WheelKey]:
        return self._axle_keys.get(axle, [])

    def _timing(self, axle: int) -> tuple[float, float]:
        """(t_mid s, speed m/s) of an axle from its window headers; the slower wheel's speed."""
        timing = self._timings.get(axle)
        if timing is None:  # dropped by add_window when the other wheel's window arrives
            headers = [self._windows[k].header for k in self._keys_of(axle)]
            speed_mps = max(min(h.speed_kmh for h in headers), self.params.min_speed_kmh) / 3.6
            timing = self._timings[axle] = (min(h.t_center_s for h in headers), speed_mps)
        return timing

    def _release(self) -> dict[WheelKey, FlatWheelResult]:
        """Decide axles in index order; while one waits for its context, later axles that need
        none (no surviving hit) are decided too, as their verdict cannot depend on it."""
        released: dict[WheelKey, FlatWheelResult] = {}
        if self._final is None and not self._progress:
            return released  # no wheel's health is known yet: none can be prepared (a batch's windows)
        axle, waiting = self._next_axle, False
        axles = sorted(self._axle_keys) if self._final is not None else []
        while True:
            if self._final is None:
                if len(self._keys_of(axle)) < len(SIDES):
                    break
            else:
                at = bisect.bisect_left(axles, axle)
                if at == len(axles):
                    break
                axle = axles[at]
            if not self._settled(axle):
                decided = self._judge_axle(axle, alone_only=waiting)
                if decided is None:
                    if waiting:
                        break
                    waiting = True
                else:
                    released.update(decided)
            if not waiting:
                self._next_axle = axle + 1
            axle += 1
        return released

    def _settled(self, axle: int) -> bool:
        return axle in self._at_finish or all(k in self._decided for k in self._keys_of(axle))

    def _judge_axle(self, axle: int, alone_only: bool) -> dict[WheelKey, FlatWheelResult] | None:
        """Decide an axle if the rule allows: its results ({} if left to finish), or None to wait.

        ``alone_only``: an earlier axle is still waiting, so only an axle that needs no context
        can be decided now.
        """
        t_mid, speed = self._timing(axle)
        keys = self._keys_of(axle)
        if not self._prepare(axle, t_mid):
            return None
        alone = [self._alone[k] for k in keys]
        if any(j is None for j in alone):
            self._at_finish.add(axle)
            return {}
        if not any(i not in j.rejected for j in alone for i in range(len(j.hits))):
            return self._decide({k: _fresh(self._alone[k]) for k in keys}, keys)
        if alone_only:
            return None
        reach_s = self.context_m / speed
        horizon = self._known_at(t_mid + reach_s)
        if horizon is None:
            return None
        if self._final is None:
            published = range(1, horizon.axles_published + 1)
            if any((a, s) not in self._windows for a in published for s in SIDES):
                return None
            candidates = {a for a in published if a != axle}
        else:
            candidates = {a for a, _ in self._windows if a != axle}
        context = sorted(a for a in candidates if abs(self._timing(a)[0] - t_mid) <= reach_s)
        later = [a for a in context if a > axle]
        for a in later:
            self._prepare(a, self._timing(a)[0])
        if (any(a in self._at_finish for a in context if a < axle)
                or any(self._alone[k] is None for a in later for k in self._keys_of(a))):
            self._at_finish.add(axle)
            return {}
        judged = {k: self._decided[k] for a in context if a < axle for k in self._keys_of(a)}
        targets = keys + [k for a in later for k in self._keys_of(a)]
        judged.update({k: _fresh(self._alone[k]) for k in targets})
        self._mark_context(judged, set(targets))
        return self._decide(judged, keys)

    def _prepare(self, axle: int, t_mid: float) -> bool:
        """Prepare and judge alone the axle's wheels with the health known at its t_mid; False if not known yet.

        At :meth:`finish` no message can arrive any more, so the health of every wheel still
        waiting is settled: they are all prepared now, in one stacked pass per health.
        """
        if all(k in self._wheels for k in self._keys_of(axle)):
            return True
        if self._known_at(t_mid) is None:
            return False
        axles = [axle] if self._final is None else sorted({a for a, _ in self._windows})
        by_health: dict[int, tuple[PassageProgress, list[WheelKey]]] = {}
        for a in axles:
            keys = [k for k in self._keys_of(a) if k not in self._wheels]
            if keys:
                known = self._known_at(t_mid if a == axle else self._timing(a)[0])
                by_health.setdefault(id(known), (known, []))[1].extend(keys)
        for known, keys in by_health.values():
            unusable = unusable_gratings(self.layout, known.sensor_health)
            wheels = prepare_wheels(self.layout, [self._windows[k] for k in keys], unusable, self.params)
            self._wheels.update(zip(keys, wheels))
            self._judge_alone(keys)
        return True

    def _judge_alone(self, keys: list[WheelKey]) -> None:
        """Judge prepared wheels on the site's learning alone, those that are site-ready (else ``_alone`` is None)."""
        ready = []
        for key in keys:
            self._alone[key] = None
            usable = set(self._wheels[key].grating_ids)
            if (len(usable & self._site_posteriors.keys()) >= self.params.min_gratings
                    or len(usable) < self.params.min_gratings):
                ready.append(key)
        wheels = [self._wheels[k] for k in ready]
        ys = normalised_strains(wheels, self._site_ideal, self.params.own_zone_m)
        for key, y, judged in zip(ready, ys, judge_wheels(wheels, ys, self._site_posteriors, self.params)):
            mark_side_lobes(judged, self.params)
            self._normalised[key] = y
            self._alone[key] = judged

    def _mark_context(self, judged: dict[WheelKey, Judged], targets: set[WheelKey]) -> None:
        circumferences = {key: self._circumference_m(key) for key in judged}
        timing = {key: self._timing(key[0]) for key in judged}
        mark_echoes(judged, timing, self.params, targets)
        mark_ringing(judged, circumferences, timing, self._half_array_m, self.params, targets)

    def _decide(self, judged: dict[WheelKey, Judged], keys: list[WheelKey]) -> dict[WheelKey, FlatWheelResult]:
        for key in keys:
            self._decided[key] = judged[key]
            self._results[key] = self._result(judged[key], {}, "site: posterior and ideal response "
                                              "learned from earlier passages")
        return {key: self._results[key] for key in keys}

    def _circumference_m(self, key: WheelKey) -> tuple[float, float]:
        diameter = self._windows[key].header.wheel_diameter_m
        if diameter:
            return np.pi * diameter, np.pi * diameter
        low, high = self.params.unknown_diameter_range_m
        return np.pi * low, np.pi * high

    def _result(self, judged: Judged, outliers: dict[str, int], basis: str) -> FlatWheelResult:
        diameter = self._windows[judged.wheel.key].header.wheel_diameter_m or self.params.nominal_wheel_diameter_m
        return wheel_result(judged, diameter, self._circumference_m(judged.wheel.key), outliers, basis,
                            self.params, sleepers_x_m=self.layout.sleepers_x_m)


def detect_flats(layout: Layout, passage: PassageRecord, windows: list[WheelWindow],
                 params: FlatParams, state: FlatSiteState | None
                 ) -> tuple[dict[WheelKey, FlatWheelResult], FlatSiteState]:
    """Judge every wheel of one passage for flats: a :class:`FlatPassage` fed every window, then finished.

    Parameters
    ----------
    layout : Layout
        The site layout the windows were made against.
    passage : PassageRecord
    windows : list of WheelWindow
        The passage's wheel windows, any order (taken sorted by (axle_index, side)).
    params : FlatParams
    state : FlatSiteState or None
        What the site learned from earlier passages; None starts from scratch.

    Returns
    -------
    results : dict of (axle_index, side) to FlatWheelResult
    new_state : FlatSiteState
    """
    started = PassageStarted(passage_id=passage.passage_id, site=passage.site, layout_id=passage.layout_id,
                             t_start_s=passage.t_start_s)
    flats = FlatPassage(layout, started, params, state)
    for window in sorted(windows, key=lambda w: (w.header.axle_index, w.header.side)):
        flats.add_window(window)
    return flats.finish(passage)
