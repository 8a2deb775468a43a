"""The status page served at ``/`` (plain HTML, an inline SVG Gantt chart of the current
folder, the next suggestions, Λ); it refreshes itself every 2 s from the JSON API."""

STATUS_PAGE = """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>hrc_torchrl live cell</title>
<style>
  body { font-family: sans-serif; margin: 16px; background: #f6f7f9; color: #1d2330; }
  h1 { font-size: 20px; margin: 0 0 8px 0; }
  .cards { display: flex; gap: 12px; flex-wrap: wrap; margin: 8px 0 12px 0; }
  .card { background: #fff; border: 1px solid #d5d9e0; border-radius: 6px; padding: 8px 12px; min-width: 140px; }
  .card b { display: block; font-size: 12px; color: #5a6372; }
  .card span { font-size: 18px; }
  #gantt { background: #fff; border: 1px solid #d5d9e0; border-radius: 6px; }
  table { border-collapse: collapse; background: #fff; margin-top: 12px; font-size: 13px; }
  td, th { border: 1px solid #d5d9e0; padding: 2px 8px; text-align: right; }
  #error { color: #b00020; }
  select { font-size: 14px; }
</style>
</head>
<body>
<h1>Live cell: <span id="title">no session yet</span></h1>
<div>session <select id="pick"></select> <span id="error"></span></div>
<div class="cards">
  <div class="card"><b>folder</b><span id="folder">-</span></div>
  <div class="card"><b>clock (min)</b><span id="clock">-</span></div>
  <div class="card"><b>stress &Lambda;</b><span id="stress">-</span>
    <svg width="120" height="10"><rect width="120" height="10" fill="#e3e6eb"></rect>
      <rect id="stressbar" width="0" height="10" fill="#d9822b"></rect></svg></div>
  <div class="card"><b>next: cobot</b><span id="next-cobot">-</span></div>
  <div class="card"><b>next: operator</b><span id="next-operator">-</span></div>
</div>
<svg id="gantt" width="900" height="170" xmlns="http://www.w3.org/2000/svg"></svg>
<table><thead><tr><th>folder</th><th>agent</th><th>task</th><th>start</th><th>end</th></tr></thead>
<tbody id="rows"></tbody></table>
<script>
"use strict";
const token = new URLSearchParams(location.hash.slice(1)).get("token");
const headers = token ? {"Authorization": "Bearer " + token} : {};
const COLORS = {cobot: "#3b7dd8", operator: "#2e9e5b", rest: "#9aa3b0"};
let chosen = new URLSearchParams(location.search).get("session");

async function api(path) {
  const r = await fetch(path, {headers});
  if (!r.ok) throw new Error(path + ": HTTP " + r.status);
  return r.json();
}
function text(id, value) { document.getElementById(id).textContent = value; }
function svg(tag, attrs, content) {
  const el = document.createElementNS("http://www.w3.org/2000/svg", tag);
  for (const [k, v] of Object.entries(attrs)) el.setAttribute(k, v);
  if (content !== undefined) el.textContent = content;
  return el;
}
function suggestion(d) {
  if (!d) return "-";
  if (d.kind === "task") return "task " + d.task;
  if (d.kind === "busy") return "busy (task " + d.task + ")";
  return d.kind;
}
function drawGantt(st) {
  const g = document.getElementById("gantt");
  while (g.firstChild) g.removeChild(g.firstChild);
  const folder = st.terminated ? st.folder : st.folder;
  const rows = st.schedule.filter(r => r.iteration === folder);
  const t0 = rows.length ? Math.min(...rows.map(r => r.start)) : st.clock;
  const t1 = Math.max(st.clock, ...rows.map(r => r.end === null ? st.clock : r.end), t0 + 1e-3);
  const left = 80, width = 800, lanes = ["cobot", "operator", "rest"];
  const x = t => left + (t - t0) / (t1 - t0) * width;
  lanes.forEach((lane, i) => {
    g.appendChild(svg("text", {x: 8, y: 30 + i * 40, "font-size": 13}, lane));
    g.appendChild(svg("line", {x1: left, x2: left + width, y1: 40 + i * 40, y2: 40 + i * 40,
                               stroke: "#e3e6eb"}));
  });
  for (const r of rows) {
    const lane = lanes.indexOf(r.agent), end = r.end === null ? st.clock : r.end;
    const open = r.end === null;
    const rect = svg("rect", {x: x(r.start), y: 14 + lane * 40, width: Math.max(2, x(end) - x(r.start)),
                              height: 26, fill: COLORS[r.agent], opacity: open ? 0.55 : 1,
                              stroke: "#1d2330", "stroke-width": 0.5,
                              "data-task": r.task === null ? "rest" : r.task});
    rect.appendChild(svg("title", {}, (r.task === null ? "rest" : "task " + r.task) + ": " +
                                      r.start.toFixed(3) + "-" + (open ? "…" : end.toFixed(3)) + " min"));
    g.appendChild(rect);
    if (r.task !== null)
      g.appendChild(svg("text", {x: x(r.start) + 3, y: 32 + lane * 40, "font-size": 11, fill: "#fff"}, r.task));
  }
  g.appendChild(svg("line", {x1: x(st.clock), x2: x(st.clock), y1: 8, y2: 135, stroke: "#b00020"}));
  g.appendChild(svg("text", {x: left, y: 160, "font-size": 11}, t0.toFixed(2) + " min"));
  g.appendChild(svg("text", {x: left + width - 60, y: 160, "font-size": 11}, t1.toFixed(2) + " min"));
}
function fillRows(st) {
  const body = document.getElementById("rows");
  while (body.firstChild) body.removeChild(body.firstChild);
  for (const r of st.schedule.slice().reverse().slice(0, 60)) {
    const tr = document.createElement("tr");
    tr.className = "event";
    for (const v of [r.iteration, r.agent, r.task === null ? "rest" : r.task, r.start.toFixed(3),
                     r.end === null ? "in progress" : r.end.toFixed(3)]) {
      const td = document.createElement("td"); td.textContent = v; tr.appendChild(td);
    }
    body.appendChild(tr);
  }
}
async function refresh() {
  try {
    const list = await api("/api/sessions");
    const pick = document.getElementById("pick");
    pick.textContent = "";
    for (const s of list) pick.appendChild(new Option(s.session + (s.terminated ? " (done)" : ""), s.session));
    if (!chosen || !list.some(s => s.session === chosen)) {
      const open = list.filter(s => !s.terminated);
      chosen = (open.length ? open[open.length - 1] : list[list.length - 1] || {}).session;
    }
    if (!chosen) { text("error", "no session"); return; }
    pick.value = chosen;
    const st = await api("/api/sessions/" + encodeURIComponent(chosen));
    text("title", st.session + " (" + st.scheduler + ")");
    text("folder", Math.min(st.folder + 1, st.folders) + " / " + st.folders + (st.terminated ? " done" : ""));
    text("clock", st.clock.toFixed(3));
    text("stress", st.stress.toFixed(3));
    document.getElementById("stressbar").setAttribute("width", Math.round(120 * st.stress));
    const none = {kind: st.terminated ? "done" : "-"};
    text("next-cobot", suggestion(st.next.cobot || none));
    text("next-operator", suggestion(st.next.operator || none));
    drawGantt(st);
    fillRows(st);
    text("error", "");
    document.body.dataset.loaded = "1";
  } catch (e) { text("error", String(e)); }
}
document.getElementById("pick").addEventListener("change", e => { chosen = e.target.value; refresh(); });
refresh();
setInterval(refresh, 2000);
</script>
</body>
</html>
"""
