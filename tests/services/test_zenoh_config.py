"""Every rollmap Zenoh config, built-in or shipped for Compose, turns off what loses or slows data."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import zenoh

from services.zenoh_config import RECONNECT_RETRY, client_config, router_config

DOCKER_ZENOH = Path(__file__).resolve().parents[2] / "docker" / "zenoh"


CLIENT_CONFIGS = [
    pytest.param(client_config, id="client"),
    pytest.param(lambda: zenoh.Config.from_file(str(DOCKER_ZENOH / "client.json5")), id="compose-client"),
]
"""Every client config rollmap builds or ships."""


@pytest.mark.parametrize(
    "config",
    [
        pytest.param(router_config, id="router"),
        pytest.param(lambda: zenoh.Config.from_file(str(DOCKER_ZENOH / "router.json5")), id="compose-router"),
        *CLIENT_CONFIGS,
    ],
)
def test_shared_memory_and_multicast_scouting_are_off(config):
    """Shared memory: a receiver drops a reliable sample whose SHM buffer the sender's pool has
    recycled (the fuzz test lost oversized payloads that way). Multicast: slow and leaky."""
    built = config()
    assert json.loads(built.get_json("transport/shared_memory/enabled")) is False
    assert json.loads(built.get_json("scouting/multicast/enabled")) is False


@pytest.mark.parametrize("config", CLIENT_CONFIGS)
def test_clients_retry_their_router_at_least_twice_a_second(config):
    """Zenoh's default retries 1, 3 and 7 s after a router went, so a router back in 1.2 s had every
    liveliness token away for 3 s, past the API's offline debounce (timed in test_faults.py)."""
    retry = json.loads(config().get_json("connect/retry"))
    assert {k: retry[k] for k in RECONNECT_RETRY} == RECONNECT_RETRY
