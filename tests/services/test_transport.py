"""Backpressure: a full SampleQueue holds the publisher back through the hub instead of dropping."""

import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
import zenoh

from services.transport import BLOCKED_PUT_CLOSES_LINK_S, LINK_LEASE_S, SampleQueue, zenoh_config


def _sample(i: int) -> SimpleNamespace:
    """What SampleQueue reads of a zenoh.Sample."""
    return SimpleNamespace(key_expr=f"trackside/a/raw/{i}", payload=SimpleNamespace(to_bytes=lambda: b"x"))


def test_slow_subscriber_through_the_hub_slows_the_publisher_and_loses_nothing(loopback_endpoint):
    # 64 KB messages: the links and socket buffers between publisher and subscriber hold
    # about 50 MB, so 2400 of them (150 MB) cannot all be in flight at once.
    n, payload = 2400, bytes(64_000)
    hub = zenoh.open(zenoh_config("router", listen=[loopback_endpoint]))
    subscriber = zenoh.open(zenoh_config("client", connect=[loopback_endpoint]))
    publisher = zenoh.open(zenoh_config("client", connect=[loopback_endpoint]))
    try:
        q = SampleQueue(maxsize=20, block_s=5.0)
        sub = subscriber.declare_subscriber("trackside/a/raw/*", q.callback)
        pub = publisher.declare_publisher("trackside/a/raw/foot")
        time.sleep(0.5)  # the subscription reaches the publisher through the hub
        taken: list[int] = []

        def consume() -> None:  # a consumer about 1000 messages/s slow
            while len(taken) < n:
                item = q.get(timeout=BLOCKED_PUT_CLOSES_LINK_S)
                if item is None:
                    return
                taken.append(int.from_bytes(item.payload[:4], "little"))
                time.sleep(0.001)

        consumer = threading.Thread(target=consume)
        consumer.start()
        for i in range(n):
            pub.put(i.to_bytes(4, "little") + payload)
        taken_when_published = len(taken)
        consumer.join(60)
        sub.undeclare()
    finally:
        for s in (publisher, subscriber, hub):
            s.close()
    assert q.dropped == 0
    assert taken == list(range(n))
    # A callback that dropped (or queued without bound) lets the publisher finish almost
    # at once, long before the slow consumer has taken half.
    assert taken_when_published > n // 2, taken_when_published


def test_a_wedged_consumer_costs_one_wait_then_drops_without_waiting_until_it_takes_again():
    q = SampleQueue(maxsize=2, block_s=0.2)
    for i in range(2):
        q.callback(_sample(i))
    t0 = time.monotonic()
    q.callback(_sample(2))
    first_wait_s = time.monotonic() - t0
    t0 = time.monotonic()
    for i in range(3, 100):
        q.callback(_sample(i))
    shedding_s = time.monotonic() - t0
    assert q.dropped == 98
    assert first_wait_s >= 0.2 and shedding_s < 0.1
    assert q.get(timeout=0.1).key == "trackside/a/raw/0"
    q.callback(_sample(100))  # room again: queued
    t0 = time.monotonic()
    q.callback(_sample(101))  # full again: waits, as a slow (not wedged) consumer deserves
    assert time.monotonic() - t0 >= 0.2
    assert q.dropped == 99
    assert [q.get(timeout=0.1).key for _ in range(2)] == ["trackside/a/raw/1", "trackside/a/raw/100"]


@pytest.mark.parametrize("block_s", [0.0, -1.0, LINK_LEASE_S])
def test_a_wait_zenoh_would_end_by_closing_the_link_is_refused(block_s):
    with pytest.raises(ValueError, match="block_s"):
        SampleQueue(block_s=block_s)


def _link_limits_s(conf: zenoh.Config) -> tuple[float, float]:
    """(lease, wait before a blocked put closes the link) of a Zenoh config, seconds."""
    return (int(conf.get_json("transport/link/tx/lease")) / 1e3,
            int(conf.get_json("transport/link/tx/queue/congestion_control/block/wait_before_close")) / 1e6)


def test_links_outlast_the_longest_callback_wait():
    lease_s, close_s = _link_limits_s(zenoh_config("client", connect=["tcp/127.0.0.1:7447"]))
    assert (lease_s, close_s) == (LINK_LEASE_S, BLOCKED_PUT_CLOSES_LINK_S)
    assert min(lease_s, close_s) > SampleQueue().block_s


def test_a_callback_waiting_longer_than_zenohs_default_lease_loses_nothing(loopback_endpoint):
    # Zenoh's default 10 s lease would close the waiting session's link (it reads nothing,
    # keep-alives included) and lose what is in flight; 12 s is above it.
    hub = zenoh.open(zenoh_config("router", listen=[loopback_endpoint]))
    subscriber = zenoh.open(zenoh_config("client", connect=[loopback_endpoint]))
    publisher = zenoh.open(zenoh_config("client", connect=[loopback_endpoint]))
    got: list[int] = []

    def wedged_then_fast(sample) -> None:
        got.append(int.from_bytes(sample.payload.to_bytes()[:4], "little"))
        if len(got) == 1:
            time.sleep(12.0)

    try:
        sub = subscriber.declare_subscriber("trackside/a/raw/*", wedged_then_fast)
        pub = publisher.declare_publisher("trackside/a/raw/foot")
        time.sleep(0.5)
        for i in range(4000):  # about 70 MB: more than the links buffer while the callback waits
            pub.put(i.to_bytes(4, "little") + bytes(17_000))
        wait_until = time.monotonic() + 10
        while len(got) < 4000 and time.monotonic() < wait_until:
            time.sleep(0.05)
        sub.undeclare()
    finally:
        for s in (publisher, subscriber, hub):
            s.close()
    assert got == list(range(4000))


@pytest.mark.parametrize("router", ["site-router.json5", "control-room-router.json5"])
def test_deployed_routers_close_links_no_sooner_than_the_services(router):
    path = Path(__file__).resolve().parents[2] / "deploy" / "zenoh" / router
    assert _link_limits_s(zenoh.Config.from_file(str(path))) == (LINK_LEASE_S, BLOCKED_PUT_CLOSES_LINK_S)
