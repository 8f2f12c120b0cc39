"""Property-based run of every documented operation against the OpenAPI schema (schemathesis):
no server error, status codes, content types and bodies as documented.

Needs the test extra ``schemathesis`` (not part of the base install); skipped without it.
Driven through hypothesis directly because schemathesis' pytest plugin does not run under
pytest 9.  The event stream is left out: it never ends by design
(tests/services/test_api_events.py covers it).
"""

import pytest

schemathesis = pytest.importorskip("schemathesis", reason="schemathesis is not installed "
                                   "(pip install schemathesis) - the OpenAPI fuzz run is skipped")
from hypothesis import HealthCheck, given, settings  # noqa: E402  (hypothesis comes with schemathesis)

from schemathesis.specs.openapi.checks import positive_data_acceptance  # noqa: E402

from services.api.app import create_app  # noqa: E402
from tests.services.test_api_fixtures import make_passage, publish, recording_index, wheels, write_recording  # noqa: E402

KEY = "correct-horse-battery-staple"
EXAMPLES_PER_OPERATION = 30
# Rules between fields that OpenAPI cannot state, answered with 422 and the reason; every
# other check still runs on these operations: `until` must be later than `since`; a detector
# configuration's own validators (e.g. calibration speeds strictly increasing).
CROSS_FIELD_RULES = {"GET /api/v1/alarms", "POST /api/v1/sites/{site}/config"}


def test_every_operation_behaves_as_documented(tmp_path):
    app = create_app(tmp_path / "trackside.sqlite", api_key=KEY)
    for n in range(2):
        p = make_passage(t_start_s=1_797_149_702.12 + 3600 * n)
        verdicts = wheels(p, {(1, "left"): ("urgent", 0.3)})
        publish(app.state.ingestor, p, verdicts, recording_index(p, write_recording(tmp_path, p, verdicts), 1))
    schema = schemathesis.openapi.from_asgi("/openapi.json", app).exclude(path="/api/v1/events")
    failures, operations = [], 0
    for result in schema.get_all_operations():
        operation = result.ok()
        operations += 1

        @given(case=operation.as_strategy())
        @settings(max_examples=EXAMPLES_PER_OPERATION, deadline=None, database=None, derandomize=True,
                  suppress_health_check=list(HealthCheck))
        def run(case):
            excluded = [positive_data_acceptance] if operation.label in CROSS_FIELD_RULES else []
            # Both schemes given explicitly: schemathesis' auth probes then remove or spoil both.
            case.call_and_validate(headers={"X-API-Key": KEY, "Authorization": f"Bearer {KEY}"},
                                   excluded_checks=excluded)

        try:
            run()
        except Exception as err:  # noqa: BLE001  (collect every operation's failure, then report)
            failures.append(f"{operation.label}: {err}")
    assert operations >= 15
    assert not failures, "\n\n".join(failures)
