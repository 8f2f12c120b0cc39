"""Every key expression Trackside builds is canonical for Zenoh, and passage keys round-trip."""

import pytest
import zenoh

from schemas import keys

PID = keys.passage_id("demo-site", 1_765_613_702.12)
PKEY = keys.passage_key(PID)


@pytest.mark.parametrize("expr", [
    keys.raw("demo-site", "foot"), keys.passage_start("demo-site", PKEY), keys.passage("demo-site", PKEY),
    keys.wheel("demo-site", PKEY, 3, "right"), keys.verdict("demo-site", PKEY, 3, "right"),
    keys.alarm("demo-site", PKEY, 3, "right"), keys.recording("demo-site", PKEY), keys.truth("demo-site", PKEY),
    keys.alive("demo-site", "detect", "host-1"), keys.metrics("demo-site", "segment", "host-1"),
    keys.claim("demo-site", PKEY, "host-1"), keys.claim_prefix("demo-site"), keys.alive_any_site("detect"),
    keys.detect_state("demo-site"), keys.stage("demo-site", "verdict"), keys.listener_probe("demo-site"),
    keys.all_sites("alarm"), keys.alive_prefix("demo-site"), keys.passage_progress("demo-site", PKEY),
    keys.describer("demo-site"), keys.detector_config("demo-site"),
])
def test_key_expressions_are_canonical(expr):
    assert str(zenoh.KeyExpr(expr)) == expr


def test_passage_ids_are_site_and_utc_time():
    assert PID == "demo-site/2025-12-13T08:15:02.120Z"
    assert PKEY == "20251213T081502120Z"


@pytest.mark.parametrize("site", ["Demo", "a/b", "", "x*"])
def test_bad_site_names_are_refused(site):
    with pytest.raises(ValueError, match="site name"):
        keys.raw(site, "foot")
