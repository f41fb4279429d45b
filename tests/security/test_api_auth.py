"""The HTTP API's tokens, against real uvicorn processes on the secured fleet (router ACL + mapper).

One API runs as `rollmap up` would with secrets: write token from the file `rollmap secrets init`
wrote, reads open. A second one closes reads with a read token and has no write token at all.
"""

from __future__ import annotations

import asyncio
import json
import time

import httpx
import pytest
import websockets

from schemas import keys
from schemas.robot import Pose
from services.estimator.library import TerrainLibrary, TerrainSignature, save_library
from services.security import read_token

pytestmark = pytest.mark.timeout(120)

READ_TOKEN = "read-token-for-the-test-0123456789"


def library_toml(tmp_path, terrains=("grass",)) -> bytes:
    sig = TerrainSignature(cr_mean=0.07, cr_std=0.005, cutoff_hz_mean=1.2, cutoff_hz_std=0.1, n_windows=10,
                           speeds_mps=[0.2, 0.4], feature_mean=[0.07], feature_cov=[[2.5e-5]])
    path = tmp_path / "lib.toml"
    save_library(path, TerrainLibrary(feature_names=["cr"], terrains={t: sig for t in terrains}))
    return path.read_bytes()


@pytest.fixture(scope="module")
def open_api(secured_fleet, start_api, tmp_path_factory) -> tuple[str, str]:
    tmp = tmp_path_factory.mktemp("open-api")
    env = {"ROLLMAP_API_TOKEN_FILE": str(secured_fleet.secrets.api_token_file),
           "ROLLMAP_API_LIBRARY_FILE": str(tmp / "library.toml")}
    return start_api(secured_fleet, tmp / "api.log", env), read_token(secured_fleet.secrets.api_token_file)


@pytest.fixture(scope="module")
def closed_api(secured_fleet, start_api, tmp_path_factory) -> str:
    tmp = tmp_path_factory.mktemp("closed-api")
    return start_api(secured_fleet, tmp / "api.log", {"ROLLMAP_API_READ_TOKEN": READ_TOKEN})


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def assert_refused(response: httpx.Response, status: int, phrase: str) -> None:
    assert response.status_code == status, response.text
    body = response.json()
    assert phrase in body["error"] and body["field"] == "authorization"
    assert response.headers["www-authenticate"].startswith("Bearer")


def test_write_without_token_is_401_and_with_wrong_token_403(open_api, tmp_path):
    url, _ = open_api
    toml = library_toml(tmp_path)
    assert_refused(httpx.put(f"{url}/v1/terrain-library", content=toml), 401, "Authorization: Bearer")
    assert_refused(httpx.put(f"{url}/v1/terrain-library", content=b"not toml [", headers=bearer("guess")),
                   403, "not the API token")
    assert httpx.get(f"{url}/v1/terrain-library").status_code == 404


def test_write_with_token_replaces_the_library(open_api, tmp_path):
    url, token = open_api
    reply = httpx.put(f"{url}/v1/terrain-library", content=library_toml(tmp_path, ("grass", "sand")),
                      headers=bearer(token))
    assert reply.status_code == 200, reply.text
    assert reply.json() == {"terrains": ["grass", "sand"], "feature_names": ["cr"], "stored": True}
    current = httpx.get(f"{url}/v1/terrain-library").json()
    assert sorted(current["terrains"]) == ["grass", "sand"]
    assert current["terrains"]["grass"]["cr_mean"] == 0.07
    bad = httpx.put(f"{url}/v1/terrain-library", content=b'feature_names = ["cr"]\n[terrains.grass]\ncr_mean = -1\n',
                    headers=bearer(token))
    assert bad.status_code == 422 and "cr_mean" in bad.json()["error"]


def test_reads_are_open_by_default_and_see_the_secured_fleet(open_api, secured_fleet):
    url, _ = open_api
    assert httpx.get(f"{url}/v1/map").json()["frame_id"] == "map"
    r1 = secured_fleet.open("robot.r1")
    token = r1.liveliness().declare_token(keys.alive_key("r1"))
    pose = Pose(robot_id="r1", run_id="auth", seq=0, time_s=1.0, frame_id="r1/odom", child_frame_id="r1/base_link",
                x_m=1.5, y_m=-2.0, yaw_rad=0.1, speed_mps=0.3, yaw_rate_radps=0.0, distance_since_fix_m=1.0)
    deadline = time.monotonic() + 10
    seen = None
    while time.monotonic() < deadline:
        r1.put(keys.robot_key("r1", "pose"), pose.to_json_bytes())
        reply = httpx.get(f"{url}/v1/robots/r1")
        if reply.status_code == 200 and reply.json()["online"] and reply.json().get("pose"):
            seen = reply.json()
            break
        time.sleep(0.2)
    token.undeclare()
    assert seen is not None, "the API never saw robot r1 online with its pose"


def test_reads_closed_by_configuration(closed_api):
    url = closed_api
    assert_refused(httpx.get(f"{url}/v1/map"), 401, "reads are closed")
    assert_refused(httpx.get(f"{url}/v1/map", headers=bearer("wrong")), 403, "neither")
    assert httpx.get(f"{url}/v1/map", headers=bearer(READ_TOKEN)).json()["frame_id"] == "map"
    assert httpx.get(f"{url}/healthz").status_code == 200


def test_closed_reads_close_the_docs_too(closed_api):
    """The README: the read token closes every route but the probes, the OpenAPI document included."""
    for path in ("/openapi.json", "/docs", "/redoc"):
        assert_refused(httpx.get(f"{closed_api}{path}"), 401, "reads are closed")
        assert_refused(httpx.get(f"{closed_api}{path}", headers=bearer("wrong")), 403, "neither")
        assert httpx.get(f"{closed_api}{path}", headers=bearer(READ_TOKEN)).status_code == 200, path
    assert httpx.head(f"{closed_api}/readyz").status_code == 200


def test_closed_reads_close_the_stream_and_the_token_opens_it(closed_api):
    """A real WebSocket handshake to WS /v1/stream: refused with the API's 401/403 JSON before the
    accept without the token or with a wrong one; opened (hello first) with the read token."""
    url = closed_api.replace("http://", "ws://") + "/v1/stream"

    async def handshake(headers: dict[str, str]):
        try:
            async with websockets.connect(url, additional_headers=headers, open_timeout=10) as ws:
                return json.loads(await asyncio.wait_for(ws.recv(), 10))
        except websockets.InvalidStatus as exc:
            return exc.response

    for headers, status, phrase in (({}, 401, "reads are closed"), (bearer("wrong"), 403, "neither")):
        refused = asyncio.run(handshake(headers))
        assert refused.status_code == status, refused
        body = json.loads(refused.body)
        assert phrase in body["error"] and body["field"] == "authorization"
    hello = asyncio.run(handshake(bearer(READ_TOKEN)))
    assert hello["type"] == "hello", hello


def test_writes_disabled_without_a_configured_token(closed_api, tmp_path):
    reply = httpx.put(f"{closed_api}/v1/terrain-library", content=library_toml(tmp_path),
                      headers=bearer(READ_TOKEN))
    assert_refused(reply, 403, "disabled")
