"""Deployment files parse as Zenoh configs and never turn on multicast scouting or gossip."""

from pathlib import Path

import pytest
import zenoh

from services.transport import check_endpoint, zenoh_config

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


@pytest.mark.parametrize("path", sorted((DEPLOY / "zenoh").glob("*.json5")), ids=lambda p: p.name)
def test_router_configs_parse_with_multicast_and_gossip_off(path):
    conf = zenoh.Config.from_file(str(path))
    assert conf.get_json("mode") == '"router"'
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("scouting/gossip/enabled") == "false"
    assert conf.get_json("access_control/enabled") == "true"


OFF_LOOPBACK_HOSTS = ["0.0.0.0", "[::]", "10.0.0.5", "localhost"]  # every interface, a LAN address, a name


@pytest.mark.parametrize("endpoint", [f"tcp/{h}:7447" for h in OFF_LOOPBACK_HOSTS]
                         + ["udp/127.0.0.1:7447", "tcp/127.0.0.1:99999"])
def test_services_refuse_endpoints_off_loopback(endpoint):
    with pytest.raises(ValueError, match="127.0.0.1"):
        check_endpoint(endpoint)


def test_service_configs_name_explicit_loopback_endpoints_only():
    conf = zenoh_config("client", connect=["tcp/127.0.0.1:7447"])
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("scouting/gossip/enabled") == "false"
    assert conf.get_json("listen/endpoints") == "[]"


def test_every_trackside_publication_blocks_instead_of_dropping():
    conf = zenoh_config("client", connect=["tcp/127.0.0.1:7447"])
    assert '"congestion_control":"block"' in conf.get_json("qos/publication")
