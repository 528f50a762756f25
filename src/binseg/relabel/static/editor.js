// binseg label editor: the page keeps the labels it was sent (base) and a log of edits; it draws
// base + edits locally and sends the log on save, where the server replays it (relabel/edits.py) with the
// same integer rules as apply() below. Label arrays are row-major with row 0 = lowest y; the picture is
// drawn with +y up (row 0 at the bottom), as one looks down into the bin.
"use strict";

const BACKGROUND = 0, WORKPIECE = 1, IGNORE = 255;
const COLOURS = { [WORKPIECE]: [230, 40, 40], [BACKGROUND]: [40, 90, 230] };
const ALPHA = 0.45;

const state = {
  scans: [], index: 0, scan: null, base: null, depth: null, ops: [], done: 0, tool: "rectangle",
  zoom: 1, drag: null, busy: false,
};
const $ = (id) => document.getElementById(id);
const canvas = $("map"), context = canvas.getContext("2d");

function setStatus(text, kind = "") { const s = $("status"); s.textContent = text; s.className = kind; }
function isDirty() { return state.done > 0; }

// --- edits: the same rules as binseg.relabel.edits --------------------------------------------------
function applyRectangle(cells, op) {
  const [r0, r1] = [Math.min(...op.rows), Math.max(...op.rows)];
  const [c0, c1] = [Math.min(...op.cols), Math.max(...op.cols)];
  const from = op.label === BACKGROUND ? WORKPIECE : BACKGROUND;
  const { rows, cols } = state.scan;
  for (let r = Math.max(r0, 0); r <= Math.min(r1, rows - 1); r++)
    for (let c = Math.max(c0, 0); c <= Math.min(c1, cols - 1); c++)
      if (cells[r * cols + c] === from) cells[r * cols + c] = op.label;
}
function applyBrush(cells, op) {
  const { rows, cols } = state.scan, rad = op.radius;
  for (const [pr, pc] of op.points)
    for (let dr = -rad; dr <= rad; dr++)
      for (let dc = -rad; dc <= rad; dc++) {
        if (dr * dr + dc * dc > rad * rad) continue;
        const r = pr + dr, c = pc + dc;
        if (r < 0 || r >= rows || c < 0 || c >= cols) continue;
        if (cells[r * cols + c] !== IGNORE) cells[r * cols + c] = op.label;
      }
}
function currentCells() {
  const cells = state.base.slice();
  for (const op of state.ops.slice(0, state.done)) (op.tool === "rectangle" ? applyRectangle : applyBrush)(cells, op);
  return cells;
}

// --- drawing -----------------------------------------------------------------------------------------
function draw(extra) {
  if (!state.scan) return;
  const { rows, cols } = state.scan;
  const cells = currentCells();
  if (extra) (extra.tool === "rectangle" ? applyRectangle : applyBrush)(cells, extra);
  const image = context.createImageData(cols, rows);
  for (let r = 0; r < rows; r++) {
    const y = rows - 1 - r;  // row 0 = lowest y is drawn at the bottom
    for (let c = 0; c < cols; c++) {
      const i = r * cols + c, o = (y * cols + c) * 4, g = state.depth[i];
      const tint = COLOURS[cells[i]];
      image.data[o] = tint ? (1 - ALPHA) * g + ALPHA * tint[0] : g;
      image.data[o + 1] = tint ? (1 - ALPHA) * g + ALPHA * tint[1] : g;
      image.data[o + 2] = tint ? (1 - ALPHA) * g + ALPHA * tint[2] : g;
      image.data[o + 3] = 255;
    }
  }
  context.putImageData(image, 0, 0);
  $("undo").disabled = state.done === 0;
  $("redo").disabled = state.done === state.ops.length;
}
function setZoom(zoom) {
  state.zoom = Math.min(Math.max(zoom, 0.25), 32);
  canvas.style.width = `${state.scan.cols * state.zoom}px`;
  canvas.style.height = `${state.scan.rows * state.zoom}px`;
  $("zoom-level").textContent = `${Math.round(state.zoom * 100)}%`;
}
function fitZoom() {
  const view = $("viewport");
  setZoom(Math.max(0.25, Math.min((view.clientWidth - 24) / state.scan.cols, (view.clientHeight - 24) / state.scan.rows)));
}

// --- loading and saving ------------------------------------------------------------------------------
// The server refuses any /api call without the token it wrote into this page (see app.py).
const TOKEN = document.querySelector('meta[name="binseg-token"]').content;
async function send(url, options = {}) {
  const response = await fetch(url, { ...options, headers: { ...(options.headers || {}), "X-Binseg-Token": TOKEN } });
  if (!response.ok) {
    const body = await response.json().catch(() => ({}));
    throw new Error(body.detail || `${response.status} ${response.statusText}`);
  }
  return response;
}
async function request(url, options) {
  return (await send(url, options)).json();
}
function decodeLabels(text) { return Uint8Array.from(atob(text), (ch) => ch.charCodeAt(0)); }
async function loadDepth(name) {
  const image = await createImageBitmap(await (await send(`/api/scans/${name}/depth.png`)).blob(),
    { colorSpaceConversion: "none", premultiplyAlpha: "none" });
  const scratch = document.createElement("canvas");
  scratch.width = image.width; scratch.height = image.height;
  const ctx = scratch.getContext("2d");
  ctx.drawImage(image, 0, 0);
  const rgba = ctx.getImageData(0, 0, image.width, image.height).data;
  const grey = new Uint8Array(image.width * image.height);
  for (let i = 0; i < grey.length; i++) grey[i] = rgba[i * 4];  // the PNG's row 0 = lowest y, as the labels
  return grey;
}
function show(scan, depth) {
  const first = !state.scan || state.scan.rows !== scan.rows || state.scan.cols !== scan.cols;
  state.scan = scan; state.base = decodeLabels(scan.labels); state.ops = []; state.done = 0;
  if (depth) state.depth = depth;
  canvas.width = scan.cols; canvas.height = scan.rows;
  if (first) fitZoom(); else setZoom(state.zoom);
  $("scan-title").textContent = `scan ${scan.name} (${scan.index + 1} / ${scan.num_scans}) · ${scan.rows}×${scan.cols} cells of ` +
    `${scan.pixel_size_mm} mm · labels: ${scan.label_source}${scan.reviewed ? " · reviewed" : ""}`;
  $("reviewed").textContent = `reviewed ${scan.num_reviewed} / ${scan.num_scans}`;
  draw();
}
async function load(index) {
  if (state.busy) return;
  if (isDirty() && !window.confirm("This scan has unsaved edits. Leave it without saving?")) return;
  state.busy = true; setStatus("loading");
  try {
    const name = state.scans[index].name;
    const [scan, depth] = await Promise.all([request(`/api/scans/${name}`), loadDepth(name)]);
    state.index = index;
    history.replaceState(null, "", `#${name}`);
    show(scan, depth);
    setStatus("loaded");
  } catch (error) { setStatus(`could not load: ${error.message}`, "error"); }
  state.busy = false;
}
async function save() {
  if (state.busy || !state.scan) return;
  state.busy = true; setStatus("saving…");
  try {
    const scan = await request(`/api/scans/${state.scan.name}/labels`, {
      method: "POST", headers: { "Content-Type": "application/json" },
      body: JSON.stringify({ revision: state.scan.revision, operations: state.ops.slice(0, state.done) }),
    });
    state.scans[state.index].reviewed = true;
    show(scan);
    setStatus(`saved (revision ${scan.revision})`, "saved");
  } catch (error) { setStatus(`not saved: ${error.message}`, "error"); }
  state.busy = false;
}
function push(op) {
  state.ops = state.ops.slice(0, state.done); state.ops.push(op); state.done = state.ops.length;
  setStatus(`unsaved: ${state.done} edit${state.done > 1 ? "s" : ""}`, "unsaved"); draw();
}
function undo() { if (state.done > 0) { state.done--; setStatus(state.done ? `unsaved: ${state.done} edits` : "no edits", state.done ? "unsaved" : ""); draw(); } }
function redo() { if (state.done < state.ops.length) { state.done++; setStatus(`unsaved: ${state.done} edits`, "unsaved"); draw(); } }

// --- mouse -------------------------------------------------------------------------------------------
function cellAt(event) {
  const box = canvas.getBoundingClientRect();
  const col = Math.floor((event.clientX - box.left) / box.width * state.scan.cols);
  const y = Math.floor((event.clientY - box.top) / box.height * state.scan.rows);
  return [state.scan.rows - 1 - y, col];
}
function label(event) { return event.shiftKey ? WORKPIECE : BACKGROUND; }
function strokeTo(points, target) {
  // Every cell on the segment from the last point, so a fast stroke leaves no gaps (same as the server's input).
  const [r0, c0] = points[points.length - 1], [r1, c1] = target;
  const steps = Math.max(Math.abs(r1 - r0), Math.abs(c1 - c0));
  for (let s = 1; s <= steps; s++) points.push([Math.round(r0 + (r1 - r0) * s / steps), Math.round(c0 + (c1 - c0) * s / steps)]);
}
function radius() { return Math.max(0, Math.min(50, parseInt($("radius").value, 10) || 0)); }
function showSelection(drag, event) {
  const box = canvas.getBoundingClientRect(), stage = $("stage").getBoundingClientRect();
  const x0 = Math.min(drag.x, event.clientX), y0 = Math.min(drag.y, event.clientY);
  const sel = $("selection");
  Object.assign(sel.style, { left: `${x0 - stage.left}px`, top: `${y0 - stage.top}px`,
    width: `${Math.abs(event.clientX - drag.x)}px`, height: `${Math.abs(event.clientY - drag.y)}px` });
  sel.className = label(event) === WORKPIECE ? "to-workpiece" : "to-background";
  sel.hidden = false;
}
canvas.addEventListener("mousedown", (event) => {
  if (!state.scan || event.button !== 0) return;
  event.preventDefault();
  const cell = cellAt(event);
  state.drag = state.tool === "rectangle"
    ? { tool: "rectangle", start: cell, x: event.clientX, y: event.clientY }
    : { tool: "brush", points: [cell], radius: radius(), label: label(event) };
  if (state.tool === "brush") draw(state.drag);
});
window.addEventListener("mousemove", (event) => {
  if (state.scan && event.target === canvas) {
    const [row, col] = cellAt(event);
    $("cursor").textContent = `row ${row}, col ${col}`;
  }
  const drag = state.drag;
  if (!drag) return;
  if (drag.tool === "rectangle") { showSelection(drag, event); draw(rectangleOp(drag, event)); }
  else { strokeTo(drag.points, cellAt(event)); draw(drag); }
});
function rectangleOp(drag, event) {
  const end = cellAt(event);
  return { tool: "rectangle", rows: [drag.start[0], end[0]], cols: [drag.start[1], end[1]], label: label(event) };
}
window.addEventListener("mouseup", (event) => {
  const drag = state.drag;
  if (!drag) return;
  state.drag = null; $("selection").hidden = true;
  if (drag.tool === "rectangle") push(rectangleOp(drag, event));
  else push({ tool: "brush", points: drag.points, radius: drag.radius, label: drag.label });
});
$("viewport").addEventListener("wheel", (event) => {
  if (!state.scan) return;
  event.preventDefault();
  setZoom(state.zoom * (event.deltaY < 0 ? 1.25 : 0.8));
}, { passive: false });

// --- buttons and keys --------------------------------------------------------------------------------
function setTool(tool) {
  state.tool = tool;
  $("tool-rectangle").classList.toggle("active", tool === "rectangle");
  $("tool-brush").classList.toggle("active", tool === "brush");
}
$("prev").onclick = () => state.index > 0 && load(state.index - 1);
$("next").onclick = () => state.index < state.scans.length - 1 && load(state.index + 1);
$("tool-rectangle").onclick = () => setTool("rectangle");
$("tool-brush").onclick = () => setTool("brush");
$("undo").onclick = undo; $("redo").onclick = redo; $("save").onclick = save;
$("zoom-in").onclick = () => setZoom(state.zoom * 1.25);
$("zoom-out").onclick = () => setZoom(state.zoom * 0.8);
$("zoom-fit").onclick = fitZoom;
window.addEventListener("keydown", (event) => {
  if (event.target.tagName === "INPUT") return;
  const key = event.key.toLowerCase(), ctrl = event.ctrlKey || event.metaKey;
  if (ctrl && key === "z") { event.preventDefault(); event.shiftKey ? redo() : undo(); }
  else if (ctrl && key === "y") { event.preventDefault(); redo(); }
  else if (ctrl && key === "s") { event.preventDefault(); save(); }
  else if (ctrl) return;
  else if (key === "s") save();
  else if (key === "r") setTool("rectangle");
  else if (key === "b") setTool("brush");
  else if (key === "z") undo();
  else if (key === "y") redo();
  else if (key === "arrowleft" || key === "p") $("prev").onclick();
  else if (key === "arrowright" || key === "n") $("next").onclick();
  else if (key === "+" || key === "=") setZoom(state.zoom * 1.25);
  else if (key === "-") setZoom(state.zoom * 0.8);
  else if (key === "0") fitZoom();
  else if (key === "[") $("radius").value = Math.max(0, radius() - 1);
  else if (key === "]") $("radius").value = Math.min(50, radius() + 1);
});
window.addEventListener("beforeunload", (event) => { if (isDirty()) { event.preventDefault(); event.returnValue = ""; } });

(async function start() {
  try {
    const dataset = await request("/api/dataset");
    state.scans = dataset.scans;
    $("dataset-name").textContent = dataset.name;
    const wanted = state.scans.findIndex((s) => `#${s.name}` === location.hash);
    await load(wanted >= 0 ? wanted : 0);
  } catch (error) { setStatus(`could not open the dataset: ${error.message}`, "error"); }
})();
