"""The web page while the API has no router, in a real headless Chromium against a real router, mapper
and API on 127.0.0.1, with a robot's liveliness token declared from this process.

Asserted: while the router is away the page says that the robots are shown as last seen (the API's
``router_connected`` is false) and still counts the robot online, and once a router is back the note
goes and the robot is still online.
"""

from __future__ import annotations

import signal

import pytest
import zenoh

from rollmap.supervisor import Child, free_tcp_port, rollmap_command, wait_until
from schemas import keys
from services.zenoh_config import client_config

ROBOT = "w9"


@pytest.fixture
def router_stack(tmp_path):
    """(router child, its port, API URL) of a router, mapper and API; stopped afterwards."""
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    children = [Child("router", rollmap_command("router", "--listen", endpoint), tmp_path / "router.log").start()]
    try:
        children[0].wait_tcp(port)
        children.append(Child("mapper", rollmap_command("mapper", "--connect", endpoint, "--db",
                                                        str(tmp_path / "map.sqlite")), tmp_path / "mapper.log").start())
        api_port = free_tcp_port()
        children.append(Child("api", rollmap_command("api", "--connect", endpoint, "--port", str(api_port)),
                              tmp_path / "api.log").start())
        url = f"http://127.0.0.1:{api_port}"
        children[-1].wait_http_ok(f"{url}/readyz")
        yield children, port, url
    finally:
        for child in reversed(children):
            child.stop(timeout_s=10.0)


def _note_shown(driver) -> bool:
    return driver.execute_script("return !document.getElementById('robots-unseen').hidden")


def _robots_online(driver) -> int:
    return int(driver.execute_script("return document.getElementById('robot-count').dataset.count"))


def test_the_page_says_when_the_api_has_no_router(router_stack, chromium, tmp_path):
    children, port, url = router_stack
    endpoint = f"tcp/127.0.0.1:{port}"
    with zenoh.open(client_config(endpoint)) as session:
        token = session.liveliness().declare_token(keys.alive_key(ROBOT))
        driver = chromium
        driver.get(url + "/")
        assert wait_until(lambda: _robots_online(driver) == 1, timeout_s=20)
        assert not _note_shown(driver)

        children[0].proc.send_signal(signal.SIGKILL)
        children[0].proc.wait(timeout=10)
        assert wait_until(lambda: _note_shown(driver), timeout_s=10), "no note while the API has no router"
        assert _robots_online(driver) == 1  # as last seen

        children[0] = Child("router", rollmap_command("router", "--listen", endpoint), tmp_path / "router2.log").start()
        children[0].wait_tcp(port)
        assert wait_until(lambda: not _note_shown(driver), timeout_s=10), "the note stayed with the router back"
        assert _robots_online(driver) == 1
        token.undeclare()
