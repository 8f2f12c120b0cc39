"""The simulator service plays the site's train describer: an identified train is announced
on trackside/<site>/describer, on the frames' clock, before its first frame is published."""

import threading

import pytest

from interrogator_sim import load_scenario
from schemas import frames, keys
from schemas.layout import default_layout
from schemas.messages import TrainAnnouncement
from services.sim_service import SimService
from services.transport import declare_alive, open_session
from tests.conftest import wait_until
from tests.sim.helpers import one_car, scenario_dict


def test_the_announcement_is_published_before_the_trains_first_frame(loopback_endpoint):
    layout = default_layout()
    scenario = load_scenario(scenario_dict([{**one_car(90), "train_id": "EMU-0420", "vehicle_type": "emu"}]))
    hub = open_session("router", listen=[loopback_endpoint])
    listener = open_session("client", connect=[loopback_endpoint])
    heard: list[tuple[str, bytes]] = []
    lock = threading.Lock()

    def keep(sample):
        with lock:
            heard.append((str(sample.key_expr), sample.payload.to_bytes()))

    subs = [listener.declare_subscriber(keys.describer(layout.site), keep),
            listener.declare_subscriber(keys.raw(layout.site, "foot"), keep)]
    # As `trackside up` does: the simulator starts streaming once its listeners are alive.
    token = declare_alive(listener, layout.site, "listener")
    stop = threading.Event()
    service = SimService(scenario, layout, [loopback_endpoint], announce_lead_s=5.0, wait_for=["listener"])
    runner = threading.Thread(target=service.run, args=(stop,), daemon=True)
    try:
        runner.start()
        assert wait_until(lambda: sum(k.endswith("/raw/foot") for k, _ in heard) > 20, timeout_s=30)
    finally:
        stop.set()
        runner.join(timeout=10)
        token.undeclare()
        for s in subs:
            s.undeclare()
        listener.close()
        hub.close()
    with lock:
        order = list(heard)
    [(at, announcement)] = [(i, TrainAnnouncement.model_validate_json(p)) for i, (k, p) in enumerate(order)
                            if k.endswith("/describer")]
    assert announcement.train["train_id"] == "EMU-0420" and announcement.train["vehicle_type"] == "emu"
    raw_t0_s = [frames.decode(p).t0_ns / 1e9 for k, p in order if k.endswith("/raw/foot")]
    # Zenoh orders messages per key, not across keys: what matters is that the announcement
    # is in before any frame of the train's head at the array.
    heard_before = [frames.decode(p).t0_ns / 1e9 for k, p in order[:at] if k.endswith("/raw/foot")]
    assert all(t < announcement.t_expected_s for t in heard_before)
    # quiet_before 0.5 s, then the head covers 6.5 m at 25 m/s to the first grating.
    assert announcement.t_expected_s - min(raw_t0_s) == pytest.approx(0.5 + 6.5 / 25.0, abs=0.02)
