"""Fixtures of the web tests: a real fleet stack on 127.0.0.1 fed with `webstack.TRUTH`, and a
headless Chromium (Debian's ``chromium`` + ``chromium-driver``) for the page.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import httpx
import pytest
import zenoh

from rollmap.supervisor import Child, free_tcp_port, rollmap_command, wait_until
from services.zenoh_config import client_config
from webstack import WebStack, publish_truth


def start_services(tmp: Path, children: list[Child]) -> tuple[str, str]:
    """A router, a mapper and an API on 127.0.0.1, appended to ``children`` in that order (the caller
    stops them); (router endpoint, API URL) once the API is ready."""
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = Child("router", rollmap_command("router", "--listen", endpoint), tmp / "router.log").start()
    children.append(router)
    router.wait_tcp(port)
    children.append(Child("mapper", rollmap_command("mapper", "--connect", endpoint, "--db", str(tmp / "map.sqlite")),
                          tmp / "mapper.log").start())
    api_port = free_tcp_port()
    api = Child("api", rollmap_command("api", "--connect", endpoint, "--port", str(api_port)), tmp / "api.log").start()
    children.append(api)
    url = f"http://127.0.0.1:{api_port}"
    api.wait_http_ok(f"{url}/readyz")
    return endpoint, url


@pytest.fixture(scope="module")
def web_stack(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("web_stack")
    children: list[Child] = []
    try:
        endpoint, url = start_services(tmp, children)
        with zenoh.open(client_config(endpoint)) as session:
            sent = publish_truth(session)
            applied = wait_until(lambda: httpx.get(f"{url}/v1/map").json()["observations_applied"] >= sent)
            assert applied, "the mapper never applied the truth observations"
            yield WebStack(url, endpoint, session, sent)
    finally:
        for child in reversed(children):
            child.stop(timeout_s=10.0)


@pytest.fixture
def router_stack(tmp_path):
    """(children: router, mapper, API; router endpoint; API URL) of a stack of this test's own, whose
    router the test may stop and start again (``children[0]``); what it leaves in ``children`` is
    stopped afterwards."""
    children: list[Child] = []
    try:
        endpoint, url = start_services(tmp_path, children)
        yield children, endpoint, url
    finally:
        for child in reversed(children):
            child.stop(timeout_s=10.0)


CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"


@pytest.fixture
def chromium():
    """A headless Chromium whose console messages are readable with ``driver.get_log('browser')``."""
    if not (Path(CHROMIUM).exists() and Path(CHROMEDRIVER).exists()):
        pytest.skip("Debian's chromium and chromium-driver are not installed (apt-get install chromium chromium-driver)")
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    options = Options()
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                 "--window-size=1400,900", "--force-device-scale-factor=1"):
        options.add_argument(flag)
    options.binary_location = CHROMIUM
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    try:
        yield driver
    finally:
        driver.quit()
