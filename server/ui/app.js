// navheads dashboard: the episode list (GET /v1/episodes) and one episode live from its
// Server-Sent Events (GET /v1/episodes/{id}/events), formats in docs/http-contract.md.
// Plain DOM and SVG, no framework: the server embeds this file as it is.
"use strict";

const KEY_STORE = "navheads.key";
const LIST_EVERY_MS = 2000;
const RECONNECT_MS = 2000;
const SVG = "http://www.w3.org/2000/svg";

const $ = (id) => document.getElementById(id);

// ---- the key and the API --------------------------------------------------------------------

function key() {
  return sessionStorage.getItem(KEY_STORE) || "";
}

function headers() {
  const k = key();
  return k ? { Authorization: "Bearer " + k } : {};
}

// The server's error body is {"error": {"code", "message"}}; anything else is shown as it came.
async function apiError(res) {
  let code = "http_" + res.status;
  let message = res.statusText;
  try {
    const body = await res.json();
    if (body && body.error) {
      code = body.error.code;
      message = body.error.message;
    }
  } catch (_) { /* not JSON: keep the status line */ }
  const err = new Error(message);
  err.status = res.status;
  err.code = code;
  return err;
}

async function api(path) {
  const res = await fetch(path, { headers: headers(), cache: "no-store" });
  if (!res.ok) throw await apiError(res);
  return res.json();
}

function showError(err) {
  const box = $("error");
  if (!err) {
    box.hidden = true;
    box.textContent = "";
    return;
  }
  box.hidden = false;
  box.textContent = err.status
    ? `${err.status} ${err.code}: ${err.message}`
    : `cannot reach the server: ${err.message}`;
}

// ---- the episode list -----------------------------------------------------------------------

let selected = null;

async function refreshList() {
  try {
    const list = await api("/v1/episodes");
    renderList(list.episodes);
    if (!streamError) showError(null);
  } catch (err) {
    showError(err);
  }
}

function renderList(episodes) {
  const rows = $("episode-rows");
  rows.replaceChildren();
  $("no-episodes").hidden = episodes.length > 0;
  for (const ep of episodes) {
    const tr = document.createElement("tr");
    tr.dataset.id = ep.episode_id;
    if (ep.removed) tr.classList.add("removed");
    if (ep.episode_id === selected) tr.classList.add("selected");
    const first = document.createElement("td");
    first.className = "ep";
    const instr = document.createElement("span");
    instr.className = "instr";
    instr.textContent = ep.instruction;
    instr.title = ep.instruction;
    const id = document.createElement("span");
    id.className = "id";
    id.textContent = ep.episode_id;
    first.append(instr, id);
    const status = ep.removed ? "removed" : ep.status;
    const alarm = ep.anomaly && ep.anomaly.state === "anomaly";
    tr.append(first, cell(alarm ? "ANOMALY" : status), cell(ep.steps), cell(ep.anomalies_fired), cell(ep.rollbacks));
    tr.addEventListener("click", () => { location.hash = "#/episodes/" + encodeURIComponent(ep.episode_id); });
    rows.append(tr);
  }
}

function cell(text) {
  const td = document.createElement("td");
  td.textContent = String(text);
  return td;
}

// ---- one episode's stream -------------------------------------------------------------------

let stream = null;        // the AbortController of the open stream
let streamError = null;   // the stream's last error, kept on screen until it reconnects
let model = null;         // what the stream has told about the selected episode

function emptyModel(id) {
  return { id, summary: null, steps: [], rollbacks: [], camera: null, finish: null, removed: false, last: null };
}

function selectFromHash() {
  const m = location.hash.match(/^#\/episodes\/(.+)$/);
  const id = m ? decodeURIComponent(m[1]) : null;
  if (id === selected) return;
  selected = id;
  for (const tr of $("episode-rows").children) tr.classList.toggle("selected", tr.dataset.id === id);
  if (stream) stream.abort();
  stream = null;
  $("episode").hidden = !id;
  if (id) openStream(id);
}

async function openStream(id) {
  const ctl = new AbortController();
  stream = ctl;
  model = emptyModel(id);
  setStreamState("connecting", "");
  render();
  let ended = false;
  try {
    const res = await fetch(`/v1/episodes/${encodeURIComponent(id)}/events`, {
      headers: { ...headers(), Accept: "text/event-stream" }, signal: ctl.signal, cache: "no-store",
    });
    if (!res.ok) throw await apiError(res);
    streamError = null;
    showError(null);
    setStreamState("live", "live");
    ended = await readEvents(res.body, (name, data) => onEvent(name, data));
  } catch (err) {
    if (ctl.signal.aborted) return;
    streamError = err;
    showError(err);
    // A wrong key or a gone episode will not fix itself by retrying.
    if (err.status === 401 || err.status === 404) {
      setStreamState("stopped", "ended");
      return;
    }
  }
  if (ctl.signal.aborted) return;
  if (ended) {
    setStreamState(model.removed ? "removed from the server" : "finished", "ended");
    return;
  }
  setStreamState("reconnecting", "");
  setTimeout(() => { if (stream === ctl && selected === id) openStream(id); }, RECONNECT_MS);
}

// Reads an SSE body and calls `on(event, data)` per event; true when the stream said it ended.
async function readEvents(body, on) {
  const reader = body.pipeThrough(new TextDecoderStream()).getReader();
  let buffer = "";
  let name = "message";
  let data = [];
  let ended = false;
  for (;;) {
    const { value, done } = await reader.read();
    if (done) break;
    buffer += value;
    let nl;
    while ((nl = buffer.search(/\r\n|\r|\n/)) >= 0) {
      const line = buffer.slice(0, nl);
      buffer = buffer.slice(nl + (buffer.startsWith("\r\n", nl) ? 2 : 1));
      if (line === "") {
        if (data.length) {
          if (on(name, JSON.parse(data.join("\n")))) ended = true;
        }
        name = "message";
        data = [];
      } else if (line.startsWith(":")) {
        // keep-alive comment
      } else {
        const colon = line.indexOf(":");
        const field = colon < 0 ? line : line.slice(0, colon);
        let v = colon < 0 ? "" : line.slice(colon + 1);
        if (v.startsWith(" ")) v = v.slice(1);
        if (field === "event") name = v;
        else if (field === "data") data.push(v);
      }
    }
  }
  return ended;
}

// Applies one event to the model; true for the events after which the stream ends.
function onEvent(name, data) {
  switch (name) {
    case "resync":
      model = emptyModel(model.id);
      break;
    case "episode":
      model.summary = data;
      break;
    case "step":
    case "frame":
      data.kind = name;
      data.ordinal = model.steps.filter((s) => s.kind === "step").length + (name === "step" ? 1 : 0);
      model.steps.push(data);
      if (name === "step") model.last = data;
      break;
    case "camera":
      model.camera = data;
      break;
    case "rollback":
      model.rollbacks.push({ after: model.steps.filter((s) => s.kind === "step").length, rollback: data });
      break;
    case "finish":
      model.finish = data;
      break;
    case "removed":
      model.summary = data;
      model.removed = true;
      break;
    default:
      return false;
  }
  scheduleRender();
  return name === "finish" || name === "removed";
}

function setStreamState(text, cls) {
  const b = $("stream-state");
  b.textContent = text;
  b.className = "badge " + cls;
}

let renderQueued = false;
function scheduleRender() {
  if (renderQueued) return;
  renderQueued = true;
  requestAnimationFrame(() => { renderQueued = false; render(); });
}

// ---- rendering ------------------------------------------------------------------------------

const fmt = (v, digits) => (v === null || v === undefined || Number.isNaN(v) ? "–" : Number(v).toFixed(digits));
const deg = (rad) => (rad * 180) / Math.PI;

// One entry per `ActionKind` (api/src/action.rs), keyed by its wire spelling:
// server/tests/ui_action_kinds.rs holds these keys equal to the enum's serde names.
const ACTION_TEXT = {
  forward: (a) => `forward ${fmt(a.distance_m, 2)} m`,
  turn_left: (a) => `turn left ${fmt(a.angle_deg, 0)}°`,
  turn_right: (a) => `turn right ${fmt(a.angle_deg, 0)}°`,
  stop: () => "stop",
};

function actionText(a) {
  if (!a) return "–";
  return Object.hasOwn(ACTION_TEXT, a.kind) ? ACTION_TEXT[a.kind](a) : a.kind;
}

function facts(dl, pairs) {
  dl.replaceChildren();
  for (const [k, v, cls] of pairs) {
    const dt = document.createElement("dt");
    dt.textContent = k;
    const dd = document.createElement("dd");
    dd.textContent = v;
    if (cls) dd.className = cls;
    dl.append(dt, dd);
  }
}

function render() {
  if (!model) return;
  const s = model.summary;
  $("episode-title").textContent = model.id;
  $("instruction").textContent = s ? s.instruction : "";
  const last = model.last;
  const det = s && s.detector;
  $("now-step").textContent = last ? `step ${last.step}, ${last.frames} frames in the history` : "";
  $("action").textContent = last ? actionText(last.action) + (last.action.fallback ? " (fallback)" : "") : "–";
  $("raw-text").textContent = last && last.action ? `“${last.action.raw_text}”` : "";
  const an = last && last.anomaly;
  const pairs = [];
  if (an) {
    pairs.push(["state", an.fired ? "FIRED" : an.state, an.state === "anomaly" ? "state-anomaly" : "state-normal"]);
    pairs.push(["R_t", an.r_t === null ? "warm-up (fewer than W earlier steps)" : fmt(an.r_t, 4)]);
    pairs.push(["E_t", fmt(an.e_t, 4)]);
    if (det) pairs.push(["suspicious run", `${an.consecutive} / P = ${det.patience} steps`]);
  }
  if (det) {
    pairs.push(["τ", `${det.threshold} (suspicious ${det.direction || "above"})`]);
    pairs.push(["W, heads", `${det.window} steps; ${det.heads.map((h) => `[${h[0]},${h[1]}]`).join(" ")}`]);
  }
  if (last && last.banned_answer) pairs.push(["banned", last.banned_answer]);
  if (model.finish) {
    const o = model.finish.outcome;
    pairs.push(["finished", `${o.success ? "success" : "failure"}, SPL ${fmt(o.spl, 2)}`]);
  }
  facts($("detector-facts"), pairs);

  const cp = last && last.checkpoint;
  const lastRb = model.rollbacks.length ? model.rollbacks[model.rollbacks.length - 1].rollback : null;
  const shownCp = cp || (lastRb && lastRb.checkpoint);
  facts($("checkpoint"), shownCp ? [
    ["step", String(shownCp.step)],
    ["pose", `x ${fmt(shownCp.pose.x, 2)} m, y ${fmt(shownCp.pose.y, 2)} m, yaw ${fmt(deg(shownCp.pose.yaw), 1)}°`],
    ["history", `${shownCp.frames} frames`],
    ["rollbacks", String(model.rollbacks.length)],
  ] : [["", "none yet (before the first inference step)"]]);

  renderCamera();
  const steps = model.steps.filter((x) => x.kind === "step");
  renderRt(steps, det);
  renderEt(steps);
  renderHeatmaps(last, s ? s.tokens : []);
  renderPath();
  renderTimings(steps);
}

function renderCamera() {
  const img = $("camera");
  const c = model.camera;
  if (!c) {
    img.removeAttribute("src");
    $("camera-caption").textContent = "no frame yet";
    return;
  }
  const src = `data:${c.media_type};base64,${c.data}`;
  if (img.getAttribute("src") !== src) img.setAttribute("src", src);
  $("camera-caption").textContent = `posted with step ${c.step}`;
}

// ---- SVG charts -----------------------------------------------------------------------------

function el(name, attrs, parent) {
  const node = document.createElementNS(SVG, name);
  for (const [k, v] of Object.entries(attrs || {})) node.setAttribute(k, String(v));
  if (parent) parent.append(node);
  return node;
}

function text(parent, x, y, content, attrs) {
  const t = el("text", { x, y, ...(attrs || {}) }, parent);
  t.textContent = content;
  return t;
}

// About `count` round tick values covering [lo, hi].
function ticks(lo, hi, count) {
  if (!(hi > lo)) return [lo];
  const raw = (hi - lo) / Math.max(1, count);
  const mag = Math.pow(10, Math.floor(Math.log10(raw)));
  const step = [1, 2, 2.5, 5, 10].map((m) => m * mag).find((s) => s >= raw) || raw;
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) out.push(Number(v.toFixed(10)));
  return out;
}

function tickLabel(v) {
  const a = Math.abs(v);
  if (a !== 0 && (a < 0.01 || a >= 1e5)) return v.toExponential(1);
  return String(Number(v.toPrecision(6)));
}

// A chart frame: axes with ticks and titles; returns the scales.
function frame(svg, { width, height, x, y, xTitle, yTitle, xInteger }) {
  svg.replaceChildren();
  svg.setAttribute("viewBox", `0 0 ${width} ${height}`);
  const m = { left: 72, right: 14, top: 12, bottom: 40 };
  const sx = (v) => m.left + ((v - x[0]) / (x[1] - x[0] || 1)) * (width - m.left - m.right);
  const sy = (v) => height - m.bottom - ((v - y[0]) / (y[1] - y[0] || 1)) * (height - m.top - m.bottom);
  const axis = el("g", { class: "axis" }, svg);
  for (const t of ticks(y[0], y[1], 5)) {
    el("line", { class: "grid-line", x1: m.left, x2: width - m.right, y1: sy(t), y2: sy(t) }, axis);
    text(axis, m.left - 6, sy(t) + 4, tickLabel(t), { "text-anchor": "end" });
  }
  let xt = ticks(x[0], x[1], Math.min(10, Math.max(2, Math.floor(width / 70))));
  if (xInteger) xt = xt.filter((t) => Number.isInteger(t));
  for (const t of xt) {
    el("line", { x1: sx(t), x2: sx(t), y1: height - m.bottom, y2: height - m.bottom + 4 }, axis);
    text(axis, sx(t), height - m.bottom + 16, tickLabel(t), { "text-anchor": "middle" });
  }
  el("line", { x1: m.left, x2: width - m.right, y1: height - m.bottom, y2: height - m.bottom }, axis);
  el("line", { x1: m.left, x2: m.left, y1: m.top, y2: height - m.bottom }, axis);
  text(svg, (m.left + width - m.right) / 2, height - 6, xTitle, { class: "axis-title", "text-anchor": "middle" });
  const yMid = (m.top + height - m.bottom) / 2;
  text(svg, 14, yMid, yTitle, { class: "axis-title", "text-anchor": "middle", transform: `rotate(-90 14 ${yMid})` });
  return { sx, sy, m, width, height };
}

function chartWidth(svg) {
  return Math.max(320, Math.round(svg.clientWidth || 640));
}

function renderRt(steps, det) {
  const svg = $("rt-chart");
  const tau = det ? det.threshold : 1;
  const above = !det || (det.direction || "above") === "above";
  const vals = steps.map((s) => s.anomaly.r_t).filter((v) => v !== null);
  let lo = Math.min(tau, ...vals);
  let hi = Math.max(tau, ...vals);
  const pad = Math.max((hi - lo) * 0.15, 0.01);
  lo -= pad;
  hi += pad;
  const n = Math.max(steps.length, 1);
  const f = frame(svg, {
    width: chartWidth(svg), height: 240, x: [0.5, n + 0.5], y: [lo, hi],
    xTitle: "inference steps run (count, rolled-back ones included)", yTitle: "R_t (ratio)", xInteger: true,
  });
  // The suspicious side of τ, shaded.
  const yTau = f.sy(tau);
  const yEdge = above ? f.m.top : f.height - f.m.bottom;
  el("rect", { class: "suspicious-side", x: f.m.left, width: f.width - f.m.left - f.m.right,
    y: Math.min(yTau, yEdge), height: Math.abs(yTau - yEdge) }, svg);
  el("line", { class: "tau", x1: f.m.left, x2: f.width - f.m.right, y1: yTau, y2: yTau }, svg);
  text(svg, f.width - f.m.right - 4, yTau - 5, `τ = ${tau}`, { class: "tau-label", "text-anchor": "end" });
  for (const rb of model.rollbacks) {
    const x = f.sx(rb.after + 0.5);
    el("line", { class: "rollback-marker", x1: x, x2: x, y1: f.m.top, y2: f.height - f.m.bottom }, svg);
    text(svg, x + 4, f.height - f.m.bottom - 8, `↩ rollback to step ${rb.rollback.checkpoint.step}`, { class: "rollback-label" });
  }
  // Runs of steps between rollbacks are joined; a rollback breaks the line.
  let run = [];
  const flush = () => {
    if (run.length > 1) el("polyline", { class: "series", points: run.join(" ") }, svg);
    run = [];
  };
  const breaks = new Set(model.rollbacks.map((r) => r.after));
  steps.forEach((s, i) => {
    const r = s.anomaly.r_t;
    if (r !== null) run.push(`${f.sx(i + 1)},${f.sy(r)}`);
    if (breaks.has(i + 1)) flush();
  });
  flush();
  steps.forEach((s, i) => {
    const a = s.anomaly;
    const x = f.sx(i + 1);
    const warm = a.r_t === null;
    const y = warm ? f.height - f.m.bottom - 6 : f.sy(a.r_t);
    const cls = warm ? "pt warmup" : a.fired ? "pt fired" : a.consecutive > 0 ? "pt suspicious" : "pt";
    const c = el("circle", { class: cls, cx: x, cy: y, r: a.fired ? 5 : 3.5, "data-step": s.step }, svg);
    el("title", {}, c).textContent = `step ${s.step}: R_t ${warm ? "warm-up" : fmt(a.r_t, 4)}, ${a.consecutive} suspicious in a row`;
    if (a.fired) {
      el("path", { class: "fired-marker", d: `M${x - 6},${y - 16} L${x + 6},${y - 16} L${x},${y - 8} Z` }, svg);
      text(svg, x, y - 20, "fired", { class: "fired-label", "text-anchor": "middle" });
    }
  });
}

function renderEt(steps) {
  const svg = $("et-chart");
  const vals = steps.map((s) => s.anomaly.e_t);
  let lo = Math.min(...vals, 1);
  let hi = Math.max(...vals, lo + 1e-3);
  const pad = Math.max((hi - lo) * 0.15, 5e-4);
  lo = Math.max(0, lo - pad);
  hi = Math.min(1, hi + pad);
  const n = Math.max(steps.length, 1);
  const f = frame(svg, {
    width: chartWidth(svg), height: 200, x: [0.5, n + 0.5], y: [lo, hi],
    xTitle: "inference steps run (count)", yTitle: "E_t (0–1)", xInteger: true,
  });
  for (const rb of model.rollbacks) {
    const x = f.sx(rb.after + 0.5);
    el("line", { class: "rollback-marker", x1: x, x2: x, y1: f.m.top, y2: f.height - f.m.bottom }, svg);
  }
  if (steps.length > 1) el("polyline", { class: "series", points: steps.map((s, i) => `${f.sx(i + 1)},${f.sy(s.anomaly.e_t)}`).join(" ") }, svg);
  steps.forEach((s, i) => {
    const c = el("circle", { class: s.anomaly.fired ? "pt fired" : "pt", cx: f.sx(i + 1), cy: f.sy(s.anomaly.e_t), r: 3 }, svg);
    el("title", {}, c).textContent = `step ${s.step}: E_t ${fmt(s.anomaly.e_t, 5)}`;
  });
}

function heatColor(t) {
  // Dark blue to yellow, readable on the dark card.
  const stops = [[13, 8, 135], [126, 3, 168], [204, 71, 120], [248, 149, 64], [240, 249, 33]];
  const x = Math.min(1, Math.max(0, t)) * (stops.length - 1);
  const i = Math.min(stops.length - 2, Math.floor(x));
  const u = x - i;
  const c = stops[i].map((v, k) => Math.round(v + (stops[i + 1][k] - v) * u));
  return `rgb(${c[0]},${c[1]},${c[2]})`;
}

function renderHeatmaps(last, tokens) {
  const box = $("heatmaps");
  box.replaceChildren();
  const att = last && last.attention;
  if (!att) {
    $("heatmap-caption").textContent = "frames × instruction tokens, after the first inference step";
    return;
  }
  $("heatmap-caption").textContent = `frames × instruction tokens at step ${last.step}; colour: attention weight (softmax probability, per-head scale)`;
  const labels = att.tokens === tokens.length ? tokens : Array.from({ length: att.tokens }, (_, j) => `#${j}`);
  const left = 96;
  const top = 8;
  const bottom = 90;
  // Drawn at the card's pixel width, so the labels keep their size however many tokens there are.
  const width = Math.max(320, Math.round(box.clientWidth || 640));
  const cellW = Math.max(4, Math.min(40, (width - left - 70) / Math.max(1, att.tokens)));
  const cellH = 22;
  const height = top + att.frames * cellH + bottom;
  att.values.forEach((matrix, k) => {
    const wrap = document.createElement("div");
    wrap.className = "heatmap-wrap";
    const h4 = document.createElement("h4");
    const [layer, head] = att.heads[k];
    h4.textContent = `layer ${layer}, head ${head}`;
    wrap.append(h4);
    const svg = el("svg", { class: "heatmap", viewBox: `0 0 ${width} ${height}`, "data-head": `${layer}:${head}`,
      "data-rows": att.frames, "data-cols": att.tokens, role: "img" });
    let max = 0;
    let min = Infinity;
    for (const row of matrix) for (const v of row) { max = Math.max(max, v); min = Math.min(min, v); }
    const span = max - min || 1;
    matrix.forEach((row, i) => {
      const frameLabel = i === att.frames - 1 ? `frame ${i} (now)` : i === 0 ? `frame ${i} (oldest)` : `frame ${i}`;
      text(svg, left - 4, top + i * cellH + cellH * 0.7, frameLabel, { "text-anchor": "end" });
      row.forEach((v, j) => {
        const r = el("rect", { class: "cell", x: left + j * cellW, y: top + i * cellH, width: cellW - 1, height: cellH - 1,
          fill: heatColor((v - min) / span) }, svg);
        el("title", {}, r).textContent = `${frameLabel} × “${labels[j]}”: ${v.toExponential(3)}`;
      });
    });
    labels.forEach((label, j) => {
      const x = left + j * cellW + cellW / 2;
      const y = top + att.frames * cellH + 6;
      text(svg, x, y, label.length > 12 ? label.slice(0, 11) + "…" : label,
        { "text-anchor": "end", transform: `rotate(-60 ${x} ${y})`, class: "token" });
    });
    text(svg, left + (att.tokens * cellW) / 2, height - 4, "instruction token", { class: "axis-title", "text-anchor": "middle" });
    // The colour scale with its range.
    const lx = left + att.tokens * cellW + 16;
    for (let q = 0; q < 10; q++) {
      el("rect", { x: lx, y: top + (att.frames * cellH * q) / 10, width: 10, height: (att.frames * cellH) / 10 + 0.5, fill: heatColor(1 - q / 10) }, svg);
    }
    text(svg, lx + 12, top + 8, max.toExponential(1), { "text-anchor": "start" });
    text(svg, lx + 12, top + att.frames * cellH, min.toExponential(1), { "text-anchor": "start" });
    wrap.append(svg);
    box.append(wrap);
  });
}

function renderPath() {
  const svg = $("path-chart");
  const poses = model.steps.map((s) => s.pose);
  const cps = model.rollbacks.map((r) => r.rollback.checkpoint.pose);
  const all = poses.concat(cps);
  const size = Math.max(300, Math.min(chartWidth(svg), 480));
  if (!all.length) {
    frame(svg, { width: size, height: size, x: [-1, 1], y: [-1, 1], xTitle: "x (m)", yTitle: "y (m)" });
    return;
  }
  const xs = all.map((p) => p.x);
  const ys = all.map((p) => p.y);
  // Equal axes: one metre is as long across as up.
  const cx = (Math.min(...xs) + Math.max(...xs)) / 2;
  const cy = (Math.min(...ys) + Math.max(...ys)) / 2;
  const half = Math.max(0.5, (Math.max(...xs) - Math.min(...xs)) / 2, (Math.max(...ys) - Math.min(...ys)) / 2) * 1.15;
  const f = frame(svg, { width: size, height: size, x: [cx - half, cx + half], y: [cy - half, cy + half], xTitle: "x (m)", yTitle: "y (m)" });
  // Each rollback drives back to its checkpoint: that leg is drawn dashed.
  let segment = [];
  let rbIndex = 0;
  let inferenceSteps = 0;
  const draw = () => { if (segment.length > 1) el("polyline", { class: "path", points: segment.join(" ") }, svg); };
  for (const s of model.steps) {
    if (s.kind === "step") inferenceSteps++;
    segment.push(`${f.sx(s.pose.x)},${f.sy(s.pose.y)}`);
    while (rbIndex < model.rollbacks.length && model.rollbacks[rbIndex].after === inferenceSteps && s.kind === "step") {
      const cp = model.rollbacks[rbIndex].rollback.checkpoint.pose;
      draw();
      el("line", { class: "path-back", x1: f.sx(s.pose.x), y1: f.sy(s.pose.y), x2: f.sx(cp.x), y2: f.sy(cp.y) }, svg);
      segment = [`${f.sx(cp.x)},${f.sy(cp.y)}`];
      rbIndex++;
    }
  }
  draw();
  for (const s of model.steps) el("circle", { class: "pt", cx: f.sx(s.pose.x), cy: f.sy(s.pose.y), r: 2.5 }, svg);
  const cp = model.last && model.last.checkpoint;
  if (cp) {
    const x = f.sx(cp.pose.x);
    const y = f.sy(cp.pose.y);
    el("path", { class: "checkpoint", d: `M${x},${y - 7} L${x + 7},${y} L${x},${y + 7} L${x - 7},${y} Z` }, svg);
  }
  const now = poses[poses.length - 1];
  const x = f.sx(now.x);
  const y = f.sy(now.y);
  const a = -now.yaw; // SVG y grows downwards
  const tip = (r, t) => `${x + r * Math.cos(a + t)},${y + r * Math.sin(a + t)}`;
  el("polygon", { class: "robot", points: `${tip(11, 0)} ${tip(7, 2.5)} ${tip(7, -2.5)}` }, svg);
  const legend = el("g", { class: "legend" }, svg);
  text(legend, f.m.left + 6, f.m.top + 12, "▲ robot now   ◆ safe checkpoint   - - rollback", {});
}

function renderTimings(steps) {
  const svg = $("timing-chart");
  const stages = [["vision", "#58a6ff"], ["llm", "#a371f7"], ["detect", "#3fb950"], ["queue", "#d29922"]];
  const totals = steps.map((s) => s.timing_ms.total);
  const n = Math.max(steps.length, 1);
  const f = frame(svg, {
    width: chartWidth(svg), height: 200, x: [0.5, n + 0.5], y: [0, Math.max(1, ...totals) * 1.1],
    xTitle: "inference steps run (count)", yTitle: "time (ms)", xInteger: true,
  });
  const bw = Math.max(2, Math.min(18, ((f.width - f.m.left - f.m.right) / n) * 0.7));
  steps.forEach((s, i) => {
    let acc = 0;
    for (const [stage, color] of stages) {
      const v = s.timing_ms[stage] || 0;
      const r = el("rect", { x: f.sx(i + 1) - bw / 2, y: f.sy(acc + v), width: bw, height: Math.max(0, f.sy(acc) - f.sy(acc + v)), fill: color }, svg);
      el("title", {}, r).textContent = `step ${s.step} ${stage}: ${fmt(v, 1)} ms`;
      acc += v;
    }
    const t = el("circle", { class: "pt", cx: f.sx(i + 1), cy: f.sy(s.timing_ms.total), r: 2 }, svg);
    el("title", {}, t).textContent = `step ${s.step} total: ${fmt(s.timing_ms.total, 1)} ms`;
  });
  const legend = el("g", { class: "legend" }, svg);
  let lx = f.m.left + 8;
  for (const [stage, color] of stages.concat([["total (dot)", "#58a6ff"]])) {
    el("rect", { x: lx, y: f.m.top + 2, width: 10, height: 10, fill: color }, legend);
    text(legend, lx + 14, f.m.top + 11, stage, {});
    lx += 24 + stage.length * 7;
  }
}

// ---- start ----------------------------------------------------------------------------------

window.addEventListener("DOMContentLoaded", () => {
  $("key").value = key();
  $("key-form").addEventListener("submit", (e) => {
    e.preventDefault();
    sessionStorage.setItem(KEY_STORE, $("key").value.trim());
    const id = selected;
    selected = null;
    refreshList();
    if (id) location.hash = "#/episodes/" + encodeURIComponent(id);
    selectFromHash();
  });
  window.addEventListener("hashchange", selectFromHash);
  window.addEventListener("resize", scheduleRender);
  refreshList();
  setInterval(refreshList, LIST_EVERY_MS);
  selectFromHash();
});
