"""Early per-axle verdicts: PassageDetector fed windows and progress messages in any interleaving."""

import json

import numpy as np
import pytest

from pipeline.detect import DetectorConfig, PassageDetector, SiteState, detect_passage
from pipeline.flat import FlatParams, FlatSiteState, context_distance_m, detect_flats
from pipeline.segmentation import Segmenter
from schemas.messages import PassageProgress, PassageRecord, PassageStarted, WheelWindow

from tests.pipeline.conftest import feed_blocks, simulate
from tests.pipeline.test_flat_detector import FLAT_AT_40, _one_vehicle, _passages, south_gratings_lost

# One vehicle per passage gives 4 wheels per rail: let its ideal count at once.
PARAMS = FlatParams(ideal_min_wheels=1.0)
CONFIG = DetectorConfig(flat=PARAMS)
PROGRESS_STEP_S = 0.05


@pytest.fixture(scope="module")
def site_state(layout):
    """What the site learned from one earlier, healthy train."""
    passages, _ = _passages(layout, _one_vehicle(30, seed=23))
    _, flat_state = detect_flats(layout, *passages[0], PARAMS, None)
    return SiteState(flat=flat_state)


@pytest.fixture(scope="module")
def flat_passage(layout):
    passages, _ = _passages(layout, FLAT_AT_40)
    return passages[0]


def _progress(passage):
    """Progress messages every PROGRESS_STEP_S of the passage, as the segmenter's contract says."""
    times = np.arange(passage.t_start_s, passage.t_end_s, PROGRESS_STEP_S)
    return [PassageProgress(passage_id=passage.passage_id, site=passage.site, layout_id=passage.layout_id,
                            t_known_s=float(t), axles_published=sum(a.t_s <= t for a in passage.axles),
                            direction=passage.direction, sensor_health=passage.sensor_health)
            for t in times]


def _detector(layout, passage, state):
    started = PassageStarted(passage_id=passage.passage_id, site=passage.site, layout_id=passage.layout_id,
                             t_start_s=passage.t_start_s)
    return PassageDetector(layout, started, CONFIG, state, "test")


def _in_time_order(passage, windows):
    """Windows 0.1 s after their wheel passed the middle, progress 0.1 s after its t_known_s."""
    events = [(w.header.t_center_s + 0.1, 0, w) for w in windows]
    events += [(p.t_known_s + 0.1, 1, p) for p in _progress(passage)]
    return [e for _, _, e in sorted(events, key=lambda e: (e[0], e[1]))]


def _run(layout, passage, events, state):
    """Feed events; returns {key: (verdict JSON, index of the event that released it)} and the result."""
    detector = _detector(layout, passage, state)
    early = {}
    for i, event in enumerate(events):
        out = detector.add_window(event) if isinstance(event, WheelWindow) else detector.add_progress(event)
        for v in out.verdicts:
            early[(v.axle_index, v.side)] = (v.model_dump_json(), i)
    return early, detector.finish(passage)


def _shuffled(events, seed):
    """Another interleaving: windows anywhere, progress messages in their own order."""
    rng = np.random.default_rng(seed)
    slots = rng.permutation(len(events))
    windows = [e for e in events if isinstance(e, WheelWindow)]
    progress = [e for e in events if not isinstance(e, WheelWindow)]
    is_window = np.zeros(len(events), dtype=bool)
    is_window[slots[:len(windows)]] = True
    w_iter, p_iter = iter(rng.permutation(np.array(windows, dtype=object))), iter(progress)
    return [next(w_iter) if flag else next(p_iter) for flag in is_window]


def test_flat_wheel_alarms_early_with_a_pending_polygon(layout, flat_passage, site_state):
    passage, windows = flat_passage
    early, result = _run(layout, passage, _in_time_order(passage, windows), site_state)
    assert sorted(early) == sorted((w.header.axle_index, w.header.side) for w in windows)
    flat_verdict = json.loads(early[(3, "right")][0])
    assert flat_verdict["flat"]["detected"] and flat_verdict["polygon"]["status"] == "pending"
    assert flat_verdict["alarm"] != "none"
    assert [k for k, (v, _) in early.items() if json.loads(v)["flat"]["detected"]] == [(3, "right")]
    final = {(v.axle_index, v.side): v for v in result.verdicts}
    for key, (verdict, _) in early.items():
        assert json.loads(verdict)["flat"] == final[key].flat.model_dump(mode="json")
        assert final[key].polygon.status != "pending"
    assert result.evidence[(3, "right")]["flat"]["judged_on"].startswith("site")


def test_axle_released_exactly_when_its_horizon_is_known(layout, flat_passage, site_state):
    passage, windows = flat_passage
    progress = _progress(passage)
    events = list(windows) + progress  # every window first: only progress can release
    early, result = _run(layout, passage, events, site_state)
    known_at = {key: events[i].t_known_s for key, (_, i) in early.items()}
    context_s = context_distance_m(PARAMS)
    earlier_release = -np.inf
    for axle in sorted({k[0] for k in early}):
        w = next(w for w in windows if w.header.axle_index == axle)
        hits = [h for side in ("left", "right") for h in result.evidence[(axle, side)]["flat"]["hits"]]
        # Only another wheel's hit can reject a hit by echo or ringing: then the context must be known.
        needs_context = any(h["rejected"] is None or "echo" in h["rejected"] or "ringing" in h["rejected"]
                            for h in hits)
        threshold = w.header.t_center_s + (context_s / (w.header.speed_kmh / 3.6) if needs_context else 0.0)
        # An axle with context waits for the earlier ones with context; one without waits for nothing.
        expected = next(p.t_known_s for p in progress
                        if p.t_known_s >= threshold and (not needs_context or p.t_known_s >= earlier_release))
        assert known_at[(axle, "left")] == known_at[(axle, "right")] == expected
        if needs_context:
            earlier_release = expected
    assert any(result.evidence[(3, "right")]["flat"]["hits"])  # the flat axle waited for its context
    flat_axle = next(w.header for w in windows if w.header.axle_index == 3)
    assert known_at[(3, "right")] >= flat_axle.t_center_s + context_s / (flat_axle.speed_kmh / 3.6)


def test_any_interleaving_gives_the_same_verdicts(layout, flat_passage, site_state):
    passage, windows = flat_passage
    events = _in_time_order(passage, windows)
    reference, ref_result = _run(layout, passage, events, site_state)
    for seed in (1, 2):
        early, result = _run(layout, passage, _shuffled(events, seed), site_state)
        assert {k: v for k, (v, _) in early.items()} == {k: v for k, (v, _) in reference.items()}
        assert [v.model_dump_json() for v in result.verdicts] == [v.model_dump_json() for v in ref_result.verdicts]
        assert result.site_state.to_json() == ref_result.site_state.to_json()


def test_detect_passage_equals_streaming(layout, flat_passage, site_state):
    passage, windows = flat_passage
    _, streamed = _run(layout, passage, _in_time_order(passage, windows), site_state)
    batch = detect_passage(layout, passage, list(reversed(windows)), CONFIG, site_state, "test")
    assert [v.model_dump_json() for v in batch.verdicts] == [v.model_dump_json() for v in streamed.verdicts]
    assert [a.model_dump_json() for a in batch.alarms] == [a.model_dump_json() for a in streamed.alarms]
    assert batch.site_state.to_json() == streamed.site_state.to_json()


def test_first_train_at_a_new_site_is_judged_at_the_end(layout, flat_passage):
    passage, windows = flat_passage
    early, result = _run(layout, passage, _in_time_order(passage, windows), None)
    assert early == {}
    assert [(v.axle_index, v.side) for v in result.verdicts if v.flat.detected] == [(3, "right")]
    assert all(e["flat"]["judged_on"].startswith("passage") for e in result.evidence.values())
    learned = result.site_state.flat
    assert learned.ideal_half_length_m == PARAMS.own_zone_m and "NF10" in learned.ideals


def test_old_state_file_loads_and_judges_at_the_end(layout, flat_passage, site_state):
    passage, windows = flat_passage
    old = site_state.flat.to_json()
    for name in ("ideal_half_length_m", "ideal_step_m", "ideals"):
        del old[name]
    restored = FlatSiteState.from_json(json.loads(json.dumps(old)))
    assert restored.ideals == {} and restored.posteriors == site_state.flat.posteriors
    early, result = _run(layout, passage, _in_time_order(passage, windows), SiteState(flat=restored))
    assert early == {}
    assert [(v.axle_index, v.side) for v in result.verdicts if v.flat.detected] == [(3, "right")]
    assert result.site_state.flat.ideals


def test_bad_learned_ideal_names_the_field(site_state):
    data = site_state.flat.to_json()
    gid = next(iter(data["ideals"]))
    data["ideals"][gid]["ue_per_kN"] = data["ideals"][gid]["ue_per_kN"][:-1]
    with pytest.raises(ValueError, match=f"ideals.{gid}.ue_per_kN"):
        FlatSiteState.from_json(data)


def test_too_few_gratings_is_insufficient_data_early_too(layout, flat_passage, site_state):
    passage, windows = flat_passage
    early, _ = _run(layout, passage, _in_time_order(passage, south_gratings_lost(layout, windows)), site_state)
    south_wheels = [json.loads(v)["flat"] for v, _ in early.values() if json.loads(v)["rail"] == "south"]
    assert south_wheels and all(f["status"] == "insufficient_data" and not f["detected"] for f in south_wheels)


def test_progress_of_another_passage_is_refused(layout, flat_passage, site_state):
    passage, _ = flat_passage
    detector = _detector(layout, passage, site_state)
    other = _progress(passage)[0].model_copy(update={"passage_id": "demo-site/elsewhere"})
    with pytest.raises(ValueError, match="progress of passage"):
        detector.add_progress(other)


def test_segmenter_stream_releases_every_wheel_before_the_passage_record(layout, site_state):
    blocks, _ = simulate(FLAT_AT_40)
    events = feed_blocks(Segmenter(layout), blocks)
    started = next(e for e in events if isinstance(e, PassageStarted))
    detector = PassageDetector(layout, started, CONFIG, site_state, "test")
    early = {}
    for event in events:
        if isinstance(event, PassageRecord):
            result = detector.finish(event)
            break
        out = (detector.add_window(event) if isinstance(event, WheelWindow)
               else detector.add_progress(event) if isinstance(event, PassageProgress) else None)
        early.update({(v.axle_index, v.side): v for v in (out.verdicts if out else [])})
    final = {(v.axle_index, v.side): v for v in result.verdicts}
    assert sorted(early) == sorted(final)
    assert [k for k, v in early.items() if v.flat.detected] == [(3, "right")]
    assert all(early[k].flat == final[k].flat for k in final)
