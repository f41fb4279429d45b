"""The web page while the API has no router, in a real headless Chromium against a real router, mapper
and API on 127.0.0.1, with a robot's liveliness token declared from this process.

Asserted: while the router is away the page says that the robots are shown as last seen (the API's
``router_connected`` is false) and still counts the robot online, and once a router is back the note
goes and the robot is still online.
"""

from __future__ import annotations

import signal

import zenoh

from rollmap.supervisor import Child, rollmap_command, wait_until
from schemas import keys
from services.zenoh_config import client_config

ROBOT = "w9"


def _note_shown(driver) -> bool:
    return driver.execute_script("return !document.getElementById('robots-unseen').hidden")


def _robots_online(driver) -> int:
    return int(driver.execute_script("return document.getElementById('robot-count').dataset.count"))


def test_the_page_says_when_the_api_has_no_router(router_stack, chromium, tmp_path):
    children, endpoint, url = router_stack
    port = int(endpoint.rsplit(":", 1)[1])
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
