"""A detector worker takes the train describer's facts and the API's configuration changes:
the right train for the right passage, a new configuration only for passages that start
after it, and nothing it cannot trust."""

import time

import pytest
import zenoh

from pipeline.detect import DetectorConfig
from pipeline.flat import FlatParams
from schemas import keys
from schemas.layout import default_layout
from schemas.messages import ConfigChange, PassageStarted, TrainAnnouncement, dumps
from services.detect import DetectService
from services.transport import zenoh_config
from tests.conftest import free_port

T0 = 1_765_613_700.0


@pytest.fixture
def hub():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(zenoh_config("router", listen=[endpoint]))
    yield endpoint, session
    session.close()


@pytest.fixture
def worker(hub, tmp_path):
    service = DetectService(default_layout(), [hub[0]], tmp_path, instance="w-test")
    yield service
    service.close()


def _start(service, t_start_s):
    layout = service.sites["demo-site"].layout
    started = PassageStarted(passage_id=keys.passage_id(layout.site, t_start_s), site=layout.site,
                             layout_id=layout.layout_id(), t_start_s=t_start_s)
    pkey = keys.passage_key(started.passage_id)
    service.handle(keys.passage_start(layout.site, pkey), dumps(started))
    return service.sites["demo-site"].passages[pkey]


def _change(config, site="demo-site", t_s=T0, version=None):
    return ConfigChange(site=site, version=version or config.version(), config=config.model_dump(mode="json"),
                        changed_by="controller A", comment="stricter limits", t_s=t_s)


def test_an_announced_train_is_matched_to_the_passage_that_starts_near_its_expected_time(worker):
    site = "demo-site"
    for train_id, t in (("EMU-0420", T0 + 100), ("FRT-7", T0 + 400)):
        announcement = TrainAnnouncement(site=site, t_expected_s=t, tolerance_s=20,
                                         train={"schema": "trackside.train/1", "train_id": train_id})
        worker.handle(keys.describer(site), dumps(announcement))
    assert _start(worker, T0 + 405).train["train_id"] == "FRT-7"
    assert _start(worker, T0 + 250).train is None, "nothing announced within 20 s of this one"
    assert _start(worker, T0 + 95).train["train_id"] == "EMU-0420"
    assert worker.sites[site].counters.snapshot()["trains_announced"] == 2


def test_a_configuration_change_applies_to_passages_that_start_after_it(worker):
    before = _start(worker, T0 + 10)
    stricter = DetectorConfig(flat=FlatParams(min_gratings=4))
    worker.handle(keys.detector_config("demo-site"), dumps(_change(stricter)))
    after = _start(worker, T0 + 60)
    assert before.config.version() == DetectorConfig().version()
    assert after.config.version() == stricter.version()
    # An older change arriving late (the start-up query's answer) does not undo a newer one.
    worker.handle(keys.detector_config("demo-site"), dumps(_change(DetectorConfig(), t_s=T0 - 60)))
    assert _start(worker, T0 + 120).config.version() == stricter.version()


def test_a_configuration_whose_content_does_not_match_its_version_is_refused(worker):
    worker.handle(keys.detector_config("demo-site"),
                  dumps(_change(DetectorConfig(flat=FlatParams(min_gratings=4)), version="0123456789ab")))
    worker.handle(keys.detector_config("demo-site"), dumps(_change(DetectorConfig(), site="other-site")))
    counters = worker.sites["demo-site"].counters.snapshot()
    assert counters["malformed_config"] == 1 and counters["refused_foreign"] == 1
    assert _start(worker, T0).config.version() == DetectorConfig().version()


def test_a_starting_worker_fetches_the_configuration_in_force(hub, tmp_path):
    endpoint, _ = hub
    stricter = DetectorConfig(flat=FlatParams(min_gratings=5))
    api = zenoh.open(zenoh_config("client", connect=[endpoint]))
    queryable = api.declare_queryable(keys.detector_config("demo-site"), lambda q: q.reply(
        keys.detector_config("demo-site"), dumps(_change(stricter))))
    time.sleep(0.3)
    service = DetectService(default_layout(), [endpoint], tmp_path, instance="w-late")
    try:
        assert service.sites["demo-site"].config.version() == stricter.version()
    finally:
        service.close()
        queryable.undeclare()
        api.close()
