// rollmap web view: the fleet's terrain map on a canvas (pan, zoom, click for details), live over
// the API's WebSocket, plus the paper's plots per run and robot. No external libraries.
// World frame: the fleet "map" frame in metres, x right, y up (REP-103); the canvas flips y.
"use strict";

const TRAIL_POINTS = 600;
const TRAIL_STEP_M = 0.05;
const MIN_SCALE = 0.5;      // px per metre
const MAX_SCALE = 400;
const PLOT_REFRESH_MS = 15000;
const ROBOTS_REFRESH_MS = 3000;

const state = {
  meta: null,
  legend: {},
  crRange: [0, 0.15],
  cells: new Map(),          // "ix,iy" -> Cell (schemas.map.Cell)
  robots: new Map(),         // robot_id -> {x_m, y_m, yaw_rad, online, ...}
  trails: new Map(),         // robot_id -> [[x, y], ...]
  view: { scale: 10, cx: 0, cy: 0 },   // px/m and the world point at the canvas centre
  colourBy: "terrain",
  selected: null,
  updateSeq: null,
  wsOpen: false,
  dirty: true,
  fitted: false,
};

const $ = (id) => document.getElementById(id);
const canvas = $("map");
const ctx = canvas.getContext("2d");

async function getJSON(url) {
  const response = await fetch(url, { headers: { Accept: "application/json" } });
  if (!response.ok) throw new Error(`${url}: HTTP ${response.status}`);
  return response.json();
}

function setStatus(text, ok) {
  const el = $("status");
  el.textContent = text;
  el.className = "status " + (ok ? "ok" : "bad");
}

// ---- colours -------------------------------------------------------------------------------
const VIRIDIS = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];

function viridis(t) {
  const x = Math.min(1, Math.max(0, t)) * (VIRIDIS.length - 1);
  const i = Math.min(VIRIDIS.length - 2, Math.floor(x));
  const f = x - i;
  return VIRIDIS[i].map((c, k) => Math.round(c + f * (VIRIDIS[i + 1][k] - c)));
}

function terrainHex(label) {
  return state.legend[label] || "#9e9e9e";
}

function hexToRgb(hex) {
  const n = parseInt(hex.slice(1), 16);
  return [(n >> 16) & 255, (n >> 8) & 255, n & 255];
}

// Same rule as the server's tiles: alpha 64/255 at confidence 0 up to 1 at confidence 1.
function confidenceAlpha(confidence) {
  return (64 + 191 * Math.min(1, Math.max(0, confidence))) / 255;
}

function cellConfidence(cell) {
  return cell.probabilities[cell.label] ?? 0;
}

function cellFill(cell) {
  const alpha = confidenceAlpha(cellConfidence(cell));
  const [lo, hi] = state.crRange;
  const rgb = state.colourBy === "cr" ? viridis((cell.cr_mean - lo) / (hi - lo)) : hexToRgb(terrainHex(cell.label));
  return `rgba(${rgb[0]},${rgb[1]},${rgb[2]},${state.colourBy === "cr" ? 1 : alpha.toFixed(3)})`;
}

// Robots get hues 137.5 degrees apart (golden angle) in the order the page first sees them.
const robotHues = new Map();
function robotColour(robotId) {
  if (!robotHues.has(robotId)) robotHues.set(robotId, (robotHues.size * 137.508 + 210) % 360);
  return `hsl(${robotHues.get(robotId).toFixed(0)}, 85%, 40%)`;
}

// ---- view transform ------------------------------------------------------------------------
function worldToScreen(x, y) {
  const v = state.view;
  return [canvas.clientWidth / 2 + (x - v.cx) * v.scale, canvas.clientHeight / 2 - (y - v.cy) * v.scale];
}

function screenToWorld(px, py) {
  const v = state.view;
  return [v.cx + (px - canvas.clientWidth / 2) / v.scale, v.cy - (py - canvas.clientHeight / 2) / v.scale];
}

function cellAt(x, y) {
  if (!state.meta) return null;
  const res = state.meta.resolution_m;
  return state.cells.get(`${Math.floor(x / res)},${Math.floor(y / res)}`) || null;
}

function fitView() {
  let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
  const res = state.meta ? state.meta.resolution_m : 1;
  for (const c of state.cells.values()) {
    x0 = Math.min(x0, c.ix * res); y0 = Math.min(y0, c.iy * res);
    x1 = Math.max(x1, (c.ix + 1) * res); y1 = Math.max(y1, (c.iy + 1) * res);
  }
  for (const r of state.robots.values()) {
    if (r.x_m === undefined) continue;
    x0 = Math.min(x0, r.x_m - 1); y0 = Math.min(y0, r.y_m - 1);
    x1 = Math.max(x1, r.x_m + 1); y1 = Math.max(y1, r.y_m + 1);
  }
  if (!isFinite(x0)) { x0 = -10; y0 = -10; x1 = 10; y1 = 10; }
  const w = canvas.clientWidth || 800, h = canvas.clientHeight || 600;
  state.view.cx = (x0 + x1) / 2;
  state.view.cy = (y0 + y1) / 2;
  state.view.scale = clampScale(0.92 * Math.min(w / (x1 - x0), h / (y1 - y0)));
  state.dirty = true;
}

function clampScale(s) {
  return Math.min(MAX_SCALE, Math.max(MIN_SCALE, s));
}

function zoomAt(px, py, factor) {
  const [wx, wy] = screenToWorld(px, py);
  state.view.scale = clampScale(state.view.scale * factor);
  const [nx, ny] = screenToWorld(px, py);
  state.view.cx += wx - nx;
  state.view.cy += wy - ny;
  state.dirty = true;
}

// ---- drawing -------------------------------------------------------------------------------
function resizeCanvas() {
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
    canvas.width = Math.round(w * dpr);
    canvas.height = Math.round(h * dpr);
    state.dirty = true;
  }
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
}

function gridStep() {
  const target = 80 / state.view.scale;   // about 80 px between grid lines
  const pow = Math.pow(10, Math.floor(Math.log10(target)));
  for (const m of [1, 2, 5, 10]) if (m * pow >= target) return m * pow;
  return 10 * pow;
}

function drawGrid(w, h) {
  const step = gridStep();
  const [x0, y1] = screenToWorld(0, 0);
  const [x1, y0] = screenToWorld(w, h);
  ctx.lineWidth = 1;
  ctx.font = "11px sans-serif";
  ctx.fillStyle = "#78909c";
  for (let x = Math.ceil(x0 / step) * step; x <= x1; x += step) {
    const [px] = worldToScreen(x, 0);
    ctx.strokeStyle = Math.abs(x) < step / 2 ? "#90a4ae" : "#eceff1";
    ctx.beginPath(); ctx.moveTo(px, 0); ctx.lineTo(px, h); ctx.stroke();
    ctx.fillText(`${+x.toFixed(2)} m`, px + 2, h - 4);
  }
  for (let y = Math.ceil(y0 / step) * step; y <= y1; y += step) {
    const [, py] = worldToScreen(0, y);
    ctx.strokeStyle = Math.abs(y) < step / 2 ? "#90a4ae" : "#eceff1";
    ctx.beginPath(); ctx.moveTo(0, py); ctx.lineTo(w, py); ctx.stroke();
    ctx.fillText(`${+y.toFixed(2)} m`, 2, py - 2);
  }
}

function drawCells() {
  if (!state.meta) return;
  const res = state.meta.resolution_m;
  const size = res * state.view.scale;
  const pad = size < 3 ? 0.5 : 0;   // avoid hairline gaps between cells when zoomed out
  for (const cell of state.cells.values()) {
    const [px, py] = worldToScreen(cell.ix * res, (cell.iy + 1) * res);
    if (px > canvas.clientWidth || py > canvas.clientHeight || px + size < 0 || py + size < 0) continue;
    ctx.fillStyle = cellFill(cell);
    ctx.fillRect(px, py, size + pad, size + pad);
  }
  if (state.selected) {
    const [px, py] = worldToScreen(state.selected.ix * res, (state.selected.iy + 1) * res);
    ctx.strokeStyle = "#000";
    ctx.lineWidth = 2;
    ctx.strokeRect(px, py, size, size);
  }
}

function drawRobots() {
  for (const [id, trail] of state.trails) {
    if (trail.length < 2) continue;
    ctx.strokeStyle = robotColour(id);
    ctx.globalAlpha = 0.7;
    ctx.lineWidth = 2;
    ctx.beginPath();
    trail.forEach(([x, y], i) => {
      const [px, py] = worldToScreen(x, y);
      if (i === 0) ctx.moveTo(px, py); else ctx.lineTo(px, py);
    });
    ctx.stroke();
    ctx.globalAlpha = 1;
  }
  ctx.font = "bold 12px sans-serif";
  for (const [id, r] of state.robots) {
    if (r.x_m === undefined) continue;
    const [px, py] = worldToScreen(r.x_m, r.y_m);
    const s = 9;
    const c = Math.cos(-r.yaw_rad), sn = Math.sin(-r.yaw_rad);
    const pt = (fx, fy) => [px + fx * c - fy * sn, py + fx * sn + fy * c];
    ctx.fillStyle = robotColour(id);
    ctx.strokeStyle = "#fff";
    ctx.lineWidth = 2;
    ctx.globalAlpha = r.online === false ? 0.4 : 1;
    ctx.beginPath();
    ctx.moveTo(...pt(1.6 * s, 0)); ctx.lineTo(...pt(-s, 0.9 * s)); ctx.lineTo(...pt(-0.5 * s, 0)); ctx.lineTo(...pt(-s, -0.9 * s));
    ctx.closePath();
    ctx.stroke(); ctx.fill();
    ctx.fillStyle = "#111";
    ctx.fillText(id, px + 12, py - 10);
    ctx.globalAlpha = 1;
  }
}

function drawScaleBar(w, h) {
  const step = gridStep();
  const len = step * state.view.scale;
  ctx.fillStyle = "#263238";
  ctx.fillRect(w - len - 16, h - 22, len, 4);
  ctx.font = "11px sans-serif";
  ctx.fillText(`${+step.toFixed(2)} m`, w - len - 16, h - 26);
}

function draw() {
  resizeCanvas();
  if (!state.dirty) return;
  state.dirty = false;
  const w = canvas.clientWidth, h = canvas.clientHeight;
  ctx.clearRect(0, 0, w, h);
  drawGrid(w, h);
  drawCells();
  drawRobots();
  drawScaleBar(w, h);
  document.body.dataset.drawnCells = String(state.cells.size);
}

function frame() {
  draw();
  window.requestAnimationFrame(frame);
}

// ---- side panels ---------------------------------------------------------------------------
function updateCounts() {
  const perLabel = {};
  for (const c of state.cells.values()) perLabel[c.label] = (perLabel[c.label] || 0) + 1;
  const online = [...state.robots.values()].filter((r) => r.online !== false).length;
  for (const [id, n] of [["cell-count", state.cells.size], ["terrain-count", Object.keys(perLabel).length], ["robot-count", online]]) {
    $(id).textContent = String(n);
    $(id).dataset.count = String(n);
  }
  const legend = $("legend");
  legend.replaceChildren();
  const labels = new Set([...Object.keys(state.legend), ...Object.keys(perLabel)]);
  for (const label of [...labels].sort()) {
    const li = swatchItem(terrainHex(label), el("span", "", label), el("span", "n", `${perLabel[label] || 0} cells`));
    li.dataset.terrain = label;
    legend.append(li);
  }
}

function el(tag, className, text) {
  const e = document.createElement(tag);
  if (className) e.className = className;
  if (text !== undefined) e.textContent = text;
  return e;
}

function swatchItem(colour, ...children) {
  const li = el("li");
  const swatch = el("span", "swatch");
  swatch.style.background = colour;
  li.append(swatch, ...children);
  return li;
}

function row(table, key, value) {
  const tr = el("tr");
  tr.append(el("td", "", key), el("td", "", value));
  table.append(tr);
}

function showDetails(cell) {
  state.selected = cell;
  state.dirty = true;
  const panel = $("details");
  panel.hidden = false;
  panel.dataset.ix = String(cell.ix);
  panel.dataset.iy = String(cell.iy);
  panel.dataset.label = cell.label;
  const res = state.meta.resolution_m;
  $("details-title").textContent = `(${cell.ix}, ${cell.iy})`;
  const table = $("details-table");
  table.replaceChildren();
  row(table, "terrain", cell.label);
  row(table, "confidence", cellConfidence(cell).toFixed(3));
  row(table, "C_r", `${cell.cr_mean.toFixed(4)} ± ${Math.sqrt(cell.cr_var).toFixed(4)}`);
  row(table, "observations", String(cell.count));
  row(table, "evidence weight", cell.weight.toFixed(2));
  row(table, "robots", cell.robots.join(", ") || "–");
  row(table, "area", `x ${(cell.ix * res).toFixed(2)}…${((cell.ix + 1) * res).toFixed(2)} m, y ${(cell.iy * res).toFixed(2)}…${((cell.iy + 1) * res).toFixed(2)} m`);
  row(table, "last update", new Date(cell.last_update_unix_s * 1000).toISOString());
  const probs = $("details-probs");
  probs.replaceChildren();
  const entries = Object.entries(cell.probabilities).sort((a, b) => b[1] - a[1]);
  for (const [label, p] of entries) {
    const fill = el("span", "fill");
    fill.style.width = `${Math.round(150 * p)}px`;
    fill.style.background = terrainHex(label);
    const bar = el("div", "bar");
    bar.append(el("span", "name", label), fill, el("span", "", p.toFixed(3)));
    probs.append(bar);
  }
}

function renderRobotList() {
  const ul = $("robots");
  ul.replaceChildren();
  for (const [id, r] of [...state.robots].sort((a, b) => a[0].localeCompare(b[0]))) {
    const where = r.x_m === undefined ? "no map pose" : `(${r.x_m.toFixed(1)}, ${r.y_m.toFixed(1)}) m`;
    const terrain = r.current_terrain ? `, on ${r.current_terrain}` : "";
    const li = swatchItem(robotColour(id), el("span", "", `${id} ${r.online === false ? "offline" : "online"} ${where}${terrain}`));
    li.dataset.robot = id;
    ul.append(li);
  }
}

function setOptions(select, values) {
  const current = select.value;
  const have = [...select.options].map((o) => o.value);
  if (have.length === values.length && have.every((v, i) => v === values[i])) return;
  select.replaceChildren(...values.map((v) => new Option(v, v)));
  if (values.includes(current)) select.value = current;
}

async function refreshPlots() {
  const stamp = Date.now();
  const run = $("run-select").value;
  if (run) {
    $("plot-box").src = `/v1/runs/${encodeURIComponent(run)}/plots/box.png?t=${stamp}`;
    $("plot-speed").src = `/v1/runs/${encodeURIComponent(run)}/plots/torque_speed.png?t=${stamp}`;
    $("run-csv").href = `/v1/runs/${encodeURIComponent(run)}/stats.csv`;
  }
  const robot = $("robot-select").value;
  if (robot) {
    const spectrum = await getJSON(`/v1/robots/${encodeURIComponent(robot)}/spectrum`);
    const img = $("plot-spectrum");
    if (spectrum.freq_hz.length) img.src = `/v1/robots/${encodeURIComponent(robot)}/plots/spectrum.png?t=${stamp}`;
    else img.removeAttribute("src");
  }
}

async function refreshRuns() {
  const runs = await getJSON("/v1/runs");
  setOptions($("run-select"), runs.runs.map((r) => r.run_id));
  setOptions($("robot-select"), [...state.robots.keys()].sort());
}

// ---- data ----------------------------------------------------------------------------------
function addTrailPoint(id, x, y) {
  let trail = state.trails.get(id);
  if (!trail) state.trails.set(id, (trail = []));
  const last = trail[trail.length - 1];
  if (last && Math.hypot(last[0] - x, last[1] - y) < TRAIL_STEP_M) return;
  trail.push([x, y]);
  if (trail.length > TRAIL_POINTS) trail.splice(0, trail.length - TRAIL_POINTS);
}

// A cell replaces the page's copy only if it is not older: an HTTP snapshot (possibly a cached,
// stale one) that arrives after streamed updates must not put outdated cells back. Cells only
// change when the mapper applies observations, which moves last_update_unix_s and count forward.
function isNotOlder(cell, held) {
  return !held || cell.last_update_unix_s > held.last_update_unix_s ||
    (cell.last_update_unix_s === held.last_update_unix_s && cell.count >= held.count);
}

function mergeCells(cells) {
  for (const c of cells) {
    const key = `${c.ix},${c.iy}`;
    if (isNotOlder(c, state.cells.get(key))) state.cells.set(key, c);
  }
  if (state.selected) {
    const fresh = state.cells.get(`${state.selected.ix},${state.selected.iy}`);
    if (fresh && fresh !== state.selected) showDetails(fresh);
  }
  state.dirty = true;
  updateCounts();
}

// The cells of box [x0, x1) x [y0, y1), merged as they arrive. A reply the mapper truncated (more
// cells than one reply holds) is asked again in four quarters split on cell boundaries.
async function loadCells(x0, y0, x1, y1, res) {
  const reply = await getJSON(`/v1/map/cells?bbox=${[x0, y0, x1, y1].join(",")}`);
  mergeCells(reply.cells);
  const nx = Math.round((x1 - x0) / res), ny = Math.round((y1 - y0) / res);
  if (!reply.truncated || nx * ny <= 1) return;
  const xm = x0 + Math.max(1, Math.floor(nx / 2)) * res, ym = y0 + Math.max(1, Math.floor(ny / 2)) * res;
  for (const [a, b, c, d] of [[x0, y0, xm, ym], [xm, y0, x1, ym], [x0, ym, xm, y1], [xm, ym, x1, y1]]) {
    if (c > a && d > b) await loadCells(a, b, c, d, res);
  }
}

// The whole map in square chunks of at most max_bbox_area_m2 (the API refuses larger boxes), edges
// on cell boundaries: a sparse map costs one request per km^2, and a dense chunk is split by loadCells.
async function loadAllCells(meta, maxAreaM2) {
  const res = meta.resolution_m, b = meta.bbox;
  const edge = Math.max(1, Math.floor(0.999 * Math.sqrt(maxAreaM2) / res)) * res;  // 0.999: float headroom
  for (let y = b.y0_m; y < b.y1_m; y += edge) {
    for (let x = b.x0_m; x < b.x1_m; x += edge) {
      await loadCells(x, y, Math.min(x + edge, b.x1_m), Math.min(y + edge, b.y1_m), res);
    }
  }
}

async function loadMap() {
  const [meta, legend] = await Promise.all([getJSON("/v1/map"), getJSON("/v1/map/legend")]);
  if (state.meta && state.meta.resolution_m !== meta.resolution_m) state.cells.clear();  // another grid
  state.meta = meta;
  state.legend = legend.terrains;
  state.crRange = legend.cr_range;
  $("frame-id").textContent = meta.frame_id;
  if (meta.bbox) await loadAllCells(meta, legend.max_bbox_area_m2);
  updateCounts();
  // Streamed updates may have moved past this snapshot while it loaded.
  if (state.updateSeq === null || meta.update_seq > state.updateSeq) state.updateSeq = meta.update_seq;
  if (!state.fitted) { fitView(); state.fitted = true; }
  document.body.dataset.ready = "1";
}

async function loadRobots() {
  const reply = await getJSON("/v1/robots");
  $("robots-unseen").hidden = reply.router_connected !== false;  // online is then what it was before
  for (const r of reply.robots) {
    const entry = state.robots.get(r.robot_id) || {};
    entry.online = r.online;
    entry.current_terrain = r.current_terrain;
    if (r.map_pose && entry.x_m === undefined) {
      entry.x_m = r.map_pose.x_m; entry.y_m = r.map_pose.y_m; entry.yaw_rad = r.map_pose.yaw_rad;
      addTrailPoint(r.robot_id, entry.x_m, entry.y_m);
    }
    state.robots.set(r.robot_id, entry);
  }
  renderRobotList();
  updateCounts();
  state.dirty = true;
}

function onStreamMessage(event) {
  const msg = JSON.parse(event.data);
  if (msg.type === "map_update") {
    const u = msg.update;
    if (state.meta && u.resolution_m !== state.meta.resolution_m) { loadMap().catch(reportError); return; }
    state.updateSeq = u.update_seq;
    mergeCells(u.cells);
  } else if (msg.type === "poses") {
    for (const p of msg.poses) {
      const entry = state.robots.get(p.robot_id) || { online: true };
      Object.assign(entry, { x_m: p.x_m, y_m: p.y_m, yaw_rad: p.yaw_rad, run_id: p.run_id });
      state.robots.set(p.robot_id, entry);
      addTrailPoint(p.robot_id, p.x_m, p.y_m);
    }
    state.dirty = true;
  } else if (msg.type === "resync" || (msg.type === "hello" && msg.update_seq !== null && msg.update_seq !== state.updateSeq)) {
    loadMap().catch(reportError);
  }
  const seq = state.updateSeq === null ? "–" : state.updateSeq;
  setStatus(`live · update ${seq}`, true);
  $("status").dataset.live = "1";
}

function connectStream(delayMs) {
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${scheme}://${location.host}/v1/stream`);
  ws.onopen = () => { state.wsOpen = true; setStatus("live", true); };
  ws.onmessage = onStreamMessage;
  ws.onclose = () => {
    state.wsOpen = false;
    setStatus("stream closed, reconnecting…", false);
    const next = Math.min(10000, delayMs * 2);
    window.setTimeout(() => connectStream(next), delayMs);
  };
}

function reportError(err) {
  // Shown on the page, not thrown: a transient 503 (mapper restarting) must not break the view.
  setStatus(String(err.message || err), false);
}

// ---- interaction ---------------------------------------------------------------------------
function installInteraction() {
  let drag = null;
  canvas.addEventListener("pointerdown", (e) => {
    drag = { x: e.clientX, y: e.clientY, cx: state.view.cx, cy: state.view.cy, moved: false };
    canvas.setPointerCapture(e.pointerId);
  });
  canvas.addEventListener("pointermove", (e) => {
    const rect = canvas.getBoundingClientRect();
    const [wx, wy] = screenToWorld(e.clientX - rect.left, e.clientY - rect.top);
    $("cursor").textContent = `x ${wx.toFixed(2)} m, y ${wy.toFixed(2)} m`;
    if (!drag) return;
    const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
    if (Math.hypot(dx, dy) > 4) drag.moved = true;
    if (drag.moved) {
      state.view.cx = drag.cx - dx / state.view.scale;
      state.view.cy = drag.cy + dy / state.view.scale;
      state.dirty = true;
    }
  });
  canvas.addEventListener("pointerup", (e) => {
    const wasDrag = drag && drag.moved;
    drag = null;
    if (wasDrag) return;
    const rect = canvas.getBoundingClientRect();
    const cell = cellAt(...screenToWorld(e.clientX - rect.left, e.clientY - rect.top));
    if (cell) showDetails(cell);
  });
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    const rect = canvas.getBoundingClientRect();
    zoomAt(e.clientX - rect.left, e.clientY - rect.top, Math.exp(-e.deltaY * 0.0015));
  }, { passive: false });
  $("zoom-in").onclick = () => zoomAt(canvas.clientWidth / 2, canvas.clientHeight / 2, 1.5);
  $("zoom-out").onclick = () => zoomAt(canvas.clientWidth / 2, canvas.clientHeight / 2, 1 / 1.5);
  $("zoom-fit").onclick = fitView;
  $("colour-by").onchange = (e) => { state.colourBy = e.target.value; state.dirty = true; };
  $("run-select").onchange = () => refreshPlots().catch(reportError);
  $("robot-select").onchange = () => refreshPlots().catch(reportError);
  window.addEventListener("resize", () => { state.dirty = true; });
}

async function start() {
  installInteraction();
  window.requestAnimationFrame(frame);
  try {
    await loadMap();
    await loadRobots();
    await refreshRuns();
    await refreshPlots();
  } catch (err) {
    reportError(err);
  }
  connectStream(500);
  window.setInterval(() => loadRobots().catch(reportError), ROBOTS_REFRESH_MS);
  window.setInterval(() => refreshRuns().then(refreshPlots).catch(reportError), PLOT_REFRESH_MS);
}

// Hooks for tests and the console: the transform, the cell lookup and the state.
window.rollmap = { state, worldToScreen, screenToWorld, cellAt, fitView, loadMap };
start();
