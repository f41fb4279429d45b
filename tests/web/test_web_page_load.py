"""How the web page loads the map, in a real headless Chromium against the real router, mapper and API
of `web_stack` (the `TRUTH` lanes plus one cell 1.1 km away, so the map covers more than the 1 km^2
one cells request may ask for).

Asserted: the page fetches the cells in chunks the API accepts and gets every one of them; it follows
``truncated`` (replies cut short in the page's fetch, as the mapper cuts replies past its cell limit);
and a reload never replaces a cell with an older copy nor drops cells it has that the snapshot lacks.
"""

from __future__ import annotations

import httpx
import pytest

from rollmap.supervisor import wait_until
from schemas import keys
from services.mapper.synthetic import synthetic_observation
from webstack import ROBOT, RUN

FAR_M = 1100.1

TRUNCATE_CELLS_REPLIES = """
const [limit, done] = [arguments[0], arguments[arguments.length - 1]];
const original = window.fetch;
const asked = [];
window.fetch = async (url, init) => {
  const response = await original(url, init);
  if (!String(url).startsWith("/v1/map/cells")) return response;
  const body = await response.json();
  asked.push(String(url));
  if (body.cells.length > limit) { body.cells = body.cells.slice(0, limit); body.truncated = true; }
  return new Response(JSON.stringify(body), { status: 200, headers: { "Content-Type": "application/json" } });
};
window.rollmap.state.cells.clear();
window.rollmap.loadMap().then(() => { window.fetch = original; done([window.rollmap.state.cells.size, asked]); },
                              (err) => done(String(err)));
"""

RELOAD_OVER_NEWER_CELLS = """
const done = arguments[arguments.length - 1];
const cells = window.rollmap.state.cells;
const [newerKey, olderKey] = [...cells.keys()];
const newer = { ...cells.get(newerKey), last_update_unix_s: cells.get(newerKey).last_update_unix_s + 1e6,
                count: cells.get(newerKey).count + 100, label: "streamed" };
const older = { ...cells.get(olderKey), last_update_unix_s: 1, count: 0, label: "outdated" };
const extra = { ...newer, ix: 999999, iy: 999999 };
cells.set(newerKey, newer); cells.set(olderKey, older); cells.set("999999,999999", extra);
window.rollmap.loadMap().then(() => done([cells.get(newerKey) === newer, cells.get(olderKey).label,
                                          cells.get("999999,999999") === extra]), (err) => done(String(err)));
"""


@pytest.fixture(scope="module")
def wide_map(web_stack):
    """The truth plus one cell at (FAR_M, FAR_M): the map's bbox is over 1.2 km^2."""
    obs = synthetic_observation(ROBOT, RUN, 50_000, [(FAR_M, FAR_M)], label="gravel", cr=0.05)
    web_stack.session.put(keys.robot_key(ROBOT, "observation"), obs.to_json_bytes())

    def far_cell_mapped():
        meta = httpx.get(web_stack.url + "/v1/map").json()
        return meta if meta["bbox"]["x1_m"] > FAR_M else None

    meta = wait_until(far_cell_mapped)
    assert meta, "the far cell was never mapped"
    area = (meta["bbox"]["x1_m"] - meta["bbox"]["x0_m"]) * (meta["bbox"]["y1_m"] - meta["bbox"]["y0_m"])
    assert area > 1e6
    return meta


def _load_page(driver, url: str) -> None:
    driver.get(url + "/")
    assert wait_until(lambda: driver.execute_script("return document.body.dataset.ready === '1'"), timeout_s=30)


def test_page_loads_every_cell_of_a_map_wider_than_one_request(web_stack, wide_map, chromium):
    _load_page(chromium, web_stack.url)
    assert chromium.execute_script("return window.rollmap.state.cells.size") == wide_map["cell_count"]
    assert chromium.execute_script("return window.rollmap.state.cells.has(arguments[0])",
                                   f"{int(FAR_M // wide_map['resolution_m'])},{int(FAR_M // wide_map['resolution_m'])}")
    severe = [entry for entry in chromium.get_log("browser") if entry["level"] == "SEVERE"]
    assert not severe, severe


def test_page_follows_truncated_replies(web_stack, wide_map, chromium):
    _load_page(chromium, web_stack.url)
    chromium.set_script_timeout(60)
    size, asked = chromium.execute_async_script(TRUNCATE_CELLS_REPLIES, 25)
    assert size == wide_map["cell_count"], asked
    assert len(asked) > wide_map["cell_count"] / 25  # the cut chunks were asked again, in parts


def test_a_reload_keeps_newer_cells(web_stack, wide_map, chromium):
    _load_page(chromium, web_stack.url)
    chromium.set_script_timeout(60)
    kept_newer, older_label, kept_extra = chromium.execute_async_script(RELOAD_OVER_NEWER_CELLS)
    assert kept_newer and kept_extra  # the snapshot's older copy did not win, nor did the reload clear
    assert older_label != "outdated"  # while an outdated copy was replaced by the snapshot's
