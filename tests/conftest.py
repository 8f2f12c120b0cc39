import socket
import time

import pytest


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def loopback_endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def wait_until(pred, timeout_s: float = 20.0, poll_s: float = 0.05):
    """Poll ``pred`` until it returns something true (returned) or ``timeout_s`` passes
    (then its last value is returned)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(poll_s)
    return pred()
