"use strict";
// One run's page (/runs/<id>): the frame labflux watch draws, updated in place from
// /api/runs/<id>/stream. Masses in g and fluxes in g/s on the page; the JSON keeps SI units.

const runId = decodeURIComponent(location.pathname.split("/")[2] || "");
const operatorToken = (document.querySelector('meta[name="labflux-operator-token"]') || {}).content || "";
const role = (document.querySelector('meta[name="labflux-role"]') || {}).content || "observer";
const userName = (document.querySelector('meta[name="labflux-user"]') || {}).content || "";
// what the token may do (labflux.web.users): an operator confirms and stops, an admin also resumes
const mayAct = role === "operator" || role === "admin";
// for the browser tests: one object a page load, and how many frames it has drawn
window.labfluxPage = {loaded: Date.now(), updates: 0, status: null, plots: null};

const COLORS = {m: "#0969da", fit: "#cf222e", a: "#1a7f37", b: "#8250df", set: "#6e7781", ref: "#24292f"};
// One colour per Γ in the Φ(v_max) plot (Okabe & Ito's, told apart by most eyes), in the order of Γ.
const GAMMA_COLORS = ["#0072b2", "#e69f00", "#009e73", "#cc79a7", "#d55e00", "#56b4e9", "#f0e442", "#7f3c8d"];
const plots = {};
let transientS = null;
let fluxErrors = [];
let fluxColors = [];
let fluxKey = null;

function plotWidth(id) {
  return Math.max(200, document.getElementById(id).clientWidth - 4);
}

function vline(u, x, color) {
  if (x === null || x === undefined || !isFinite(x)) return;
  const min = u.scales.x.min, max = u.scales.x.max;
  if (min === undefined || x < min || x > max) return;
  const ctx = u.ctx, px = u.valToPos(x, "x", true);
  ctx.save();
  ctx.strokeStyle = color; ctx.setLineDash([4, 4]); ctx.lineWidth = devicePixelRatio;
  ctx.beginPath(); ctx.moveTo(px, u.bbox.top); ctx.lineTo(px, u.bbox.top + u.bbox.height); ctx.stroke();
  ctx.restore();
}

function errorBars(u) {
  const ctx = u.ctx;
  ctx.save();
  ctx.lineWidth = devicePixelRatio;
  const xs = u.data[0];
  for (let s = 1; s < u.data.length; s++) {
    ctx.strokeStyle = fluxColors[s] || COLORS.ref;
    const ys = u.data[s];
    for (let i = 0; i < xs.length; i++) {
      const y = ys[i], e = fluxErrors[i];
      if (y === null || !e) continue;
      const px = u.valToPos(xs[i], "x", true), lo = u.valToPos(y - e, "y", true), hi = u.valToPos(y + e, "y", true);
      const cap = 4 * devicePixelRatio;
      ctx.beginPath();
      ctx.moveTo(px, lo); ctx.lineTo(px, hi);
      ctx.moveTo(px - cap, lo); ctx.lineTo(px + cap, lo);
      ctx.moveTo(px - cap, hi); ctx.lineTo(px + cap, hi);
      ctx.stroke();
    }
  }
  ctx.restore();
}

function basePlot(id, series, axes, extra) {
  return new uPlot(Object.assign({
    width: plotWidth(id), height: 260, scales: {x: {time: false}}, series, axes,
    legend: {live: false},
  }, extra || {}), series.map(() => []), document.getElementById(id));
}

// The Φ(v_max) plot for these groups ([{label, color}], one a Γ and the unvibrated): made again
// when the groups change, so each Γ has its colour and its line in the legend.
function makeFluxPlot(groups) {
  if (plots.flux) plots.flux.destroy();
  const dots = (label, color) => ({label, stroke: color, fill: color, paths: () => null,
                                   points: {show: true, size: 8, stroke: color, fill: color}});
  fluxColors = [null, ...groups.map((grp) => grp.color)];
  plots.flux = basePlot("plot-flux", [{label: "v_max (m/s)"}, ...groups.map((grp) => dots(grp.label, grp.color))],
    [{label: "v_max (m/s)"}, {label: "Φ measured (g/s)"}], {
      hooks: {draw: [errorBars]},
      scales: {x: {time: false, range: (u, min, max) => padRange(min, max)},
               y: {range: (u, min, max) => fluxRange(u)}},
    });
}

function makePlots() {
  plots.mt = basePlot("plot-mt", [
    {label: "t (s)"},
    {label: "m (g)", stroke: COLORS.m, width: 1, points: {show: false}},
    {label: "running fit", stroke: COLORS.fit, width: 2, dash: [8, 4], points: {show: false}},
  ], [{label: "t (s)"}, {label: "m (g)"}], {hooks: {draw: [(u) => vline(u, transientS, COLORS.set)]}});
  plots.gamma = basePlot("plot-gamma", [
    {label: "t (s)"},
    {label: "Γ sensor a", stroke: COLORS.a, width: 1, points: {show: false}},
    {label: "Γ sensor b", stroke: COLORS.b, width: 1, points: {show: false}},
    {label: "set-point", stroke: COLORS.set, width: 1, dash: [4, 4], points: {show: false}},
  ], [{label: "t (s)"}, {label: "Γ"}]);
  makeFluxPlot([]);
  window.addEventListener("resize", () => {
    for (const [key, id] of [["mt", "plot-mt"], ["gamma", "plot-gamma"], ["flux", "plot-flux"]]) {
      plots[key].setSize({width: plotWidth(id), height: 260});
    }
  });
}

function padRange(min, max) {
  if (min === null || max === null || !isFinite(min)) return [0, 1];
  const span = max - min, pad = span > 0 ? 0.08 * span : Math.max(0.05 * Math.abs(max), 0.01);
  return [min - pad, max + pad];
}

function fluxRange(u) {
  let lo = Infinity, hi = -Infinity;
  for (let s = 1; s < u.data.length; s++) {
    u.data[s].forEach((y, i) => {
      if (y === null) return;
      const e = fluxErrors[i] || 0;
      lo = Math.min(lo, y - e); hi = Math.max(hi, y + e);
    });
  }
  return isFinite(lo) ? padRange(lo, hi) : [0, 1];
}

function g(x) { return x === null || x === undefined ? null : x * 1e3; }

function drawCurrent(c) {
  const mtTitle = document.getElementById("mt-title"), gammaTitle = document.getElementById("gamma-title");
  if (!c || !c.t_s.length) {
    mtTitle.textContent = "m(t): waiting for the first samples";
    gammaTitle.textContent = "Γ: waiting for the first samples";
    plots.mt.setData([[], [], []]); plots.gamma.setData([[], [], [], []]);
    return;
  }
  transientS = c.transient_s;
  const m = c.mass_kg.map(g);
  let fit = c.t_s.map(() => null), words = c.fit_note || "";
  if (c.fit) {
    const f = c.fit;
    fit = c.t_s.map((t) => (t >= f.t_start_s && t <= f.t_end_s ? g(f.intercept_kg + f.flux_kg_s * t) : null));
    words = `fit t > ${num(c.transient_s, 1)} s: Φ = ${fmt(g(f.flux_kg_s), 3)} ± ${fmt(g(f.stderr_kg_s), 3)} g/s`;
  }
  const doing = c.in_progress ? `acquiring ${fmt(c.acquired_s, 1)} of ${num(c.acquisition_s, 1)} s` : "finished";
  mtTitle.textContent = `m(t) · ${c.stem} (${doing}) · ${words}`;
  plots.mt.setData([c.t_s, m, fit]);
  if (c.vibrated) {
    const a = c.gamma_a, b = c.gamma_b;
    const last = (xs) => { for (let i = xs.length - 1; i >= 0; i--) if (xs[i] !== null) return xs[i]; return null; };
    gammaTitle.textContent = `Γ · set ${fmt(c.gamma, 2)} at ${hz(c.frequency_hz)} Hz · now a ${fmt(last(a), 2)}, b ${fmt(last(b), 2)}`;
    plots.gamma.setData([c.t_s, a, b, c.t_s.map(() => c.gamma)]);
  } else {
    gammaTitle.textContent = `Γ · ${c.stem} is unvibrated (shaker off)`;
    plots.gamma.setData([[], [], [], []]);
  }
}

function gammaOf(p) { return p.vibrated ? fmt(p.gamma, 2) : null; }

function drawPoints(points) {
  const order = points.map((p, i) => i).sort((i, j) => xOf(points[i]) - xOf(points[j]));
  const xs = order.map((i) => xOf(points[i]));
  const gammas = [...new Set(points.filter((p) => p.vibrated).map(gammaOf))].sort((a, b) => Number(a) - Number(b));
  const groups = gammas.map((gm, k) => ({label: `Γ = ${gm}`, color: GAMMA_COLORS[k % GAMMA_COLORS.length], gamma: gm}));
  if (points.some((p) => !p.vibrated)) groups.push({label: "unvibrated (v_max 0)", color: COLORS.ref, gamma: null});
  const key = groups.map((grp) => grp.label).join("|");
  if (key !== fluxKey) { makeFluxPlot(groups); fluxKey = key; }
  fluxErrors = order.map((i) => g(points[i].flux_std_kg_s));
  document.getElementById("flux-title").textContent = points.length
    ? "Φ of each point ± std of its repeats, against v_max, one colour per Γ" : "Φ(v_max): no point finished yet";
  plots.flux.setData([xs, ...groups.map((grp) => order.map((i) => (gammaOf(points[i]) === grp.gamma
    ? g(points[i].flux_kg_s) : null)))]);
  const body = document.querySelector("#points tbody");
  body.replaceChildren(...points.map((p) => el("tr", {},
    el("td", {class: "num"}, p.point),
    el("td", {class: "num"}, p.vibrated ? hz(p.frequency_hz) : "–"),
    el("td", {class: "num"}, p.vibrated ? fmt(p.gamma, 2) : "–"),
    el("td", {class: "num"}, p.vibrated ? fmt(p.vmax_m_s, 3) : "unvibrated"),
    el("td", {class: "num"}, fmt(g(p.flux_kg_s), 3)),
    el("td", {class: "num"}, fmt(g(p.flux_std_kg_s), 3)),
    el("td", {class: "num"}, p.n_repeats))));
}

function xOf(p) { return p.vibrated ? (p.vmax_m_s || 0) : 0; }

function drawState(r) {
  document.title = `labflux · ${r.id} · ${r.status}`;
  document.getElementById("title").textContent = `${r.id} · ${r.protocol || ""} · ${r.backend || ""} backend`;
  const status = document.getElementById("status");
  status.textContent = r.status; status.className = `status ${statusClass(r.status)}`;
  document.getElementById("reason").textContent = r.reason ? `(${r.reason})` : (r.error || "");
  const c = r.current;
  const where = c ? `point ${c.point} of 0–${r.n_points - 1}, repeat ${c.repeat} of 0–${r.n_repeats - 1} (${c.stem})`
                  : "no repeat started yet";
  const idle = r.idle_s !== null && r.idle_s >= 30 ? ` · last write ${Math.round(r.idle_s)} s ago` : "";
  document.getElementById("where").textContent = `${where} · repeats done ${r.acquisitions_done}/${r.n_acquisitions}${idle}`;
  const eta = r.status === "complete" ? "done" : r.status === "running" ? `ETA ${hms(r.eta_s)} at the pace so far` : "not running";
  document.getElementById("progress").textContent =
    `lab time ${progressText(r)} · wall time ${hms(r.wall_elapsed_s)} · ${eta} · started ${utcText(r.started_utc)} (${localText(r.started_utc)} here)`;
  const pct = r.progress !== null && r.progress !== undefined ? 100 * r.progress : 0;
  document.getElementById("bar-fill").style.width = `${r.status === "complete" ? 100 : pct}%`;
  document.getElementById("flags").textContent = r.flagged && r.flagged.length
    ? "flagged: " + r.flagged.map((f) => `p${f.point} r${f.repeat} ${f.why}`).join(" · ") : "";
}

let confirming = null;

function drawOperator(r) {
  const box = document.getElementById("operator"), op = r.operator, button = document.getElementById("confirm");
  box.hidden = !op;
  if (!op) { confirming = null; return; }
  document.getElementById("operator-message").textContent = op.message;
  document.getElementById("operator-since").textContent = `${op.kind} · waiting since ${utcText(op.since_utc)} · the shaker is off`;
  const note = document.getElementById("operator-note");
  if (op.confirmed) {
    button.hidden = true;
    note.textContent = `Confirmed (${op.confirmed.by}${op.confirmed.user ? " " + op.confirmed.user : ""}${op.confirmed.address ? " from " + op.confirmed.address : ""}); the run goes on.`;
  } else if (mayAct && operatorToken) {
    button.hidden = false; button.disabled = confirming === op.wait;
    button.dataset.wait = op.wait;
    if (confirming !== op.wait) note.textContent = "Confirm only once the step is done at the rig (the console's Enter does the same; the first counts).";
  } else {
    button.hidden = true;
    note.textContent = r.operator_allowed
      ? `Confirm it at the run's console, or ask an operator (${userName} is ${role}).`
      : "Confirm it at the run's console (this server was not started with --allow-operator).";
  }
}

async function confirmStep() {
  const button = document.getElementById("confirm"), note = document.getElementById("operator-note");
  const wait = Number(button.dataset.wait);
  confirming = wait; button.disabled = true; note.textContent = "confirming…";
  try {
    const res = await fetch(`/api/runs/${encodeURIComponent(runId)}/operator`, {
      method: "POST", credentials: "same-origin",
      headers: {"Content-Type": "application/json", "X-Labflux-Token": operatorToken},
      body: JSON.stringify({wait}),
    });
    const body = await res.json().catch(() => ({}));
    note.textContent = res.ok ? "Confirmed from this page; waiting for the run to go on…" : `Not confirmed: ${body.error || res.status}`;
    if (!res.ok) { confirming = null; button.disabled = false; }
  } catch (err) {
    note.textContent = `Not confirmed: ${err}`; confirming = null; button.disabled = false;
  }
}

let acting = false;

function drawActions(r) {
  // offered only to a token that may act: the server refuses the rest anyway (403)
  const stop = document.getElementById("stop"), resume = document.getElementById("resume");
  stop.hidden = !(mayAct && operatorToken && r.status === "running");
  // a run that stopped early (Ctrl-C, a stop, a fault, its process gone): its manifest says how to resume it
  const stopped = ["interrupted", "failed", "stopped"].includes(r.status);
  resume.hidden = !(role === "admin" && operatorToken && stopped);
  stop.disabled = resume.disabled = acting;
}

async function act(what, confirmText) {
  if (acting || !window.confirm(confirmText)) return;
  const note = document.getElementById("action-note");
  acting = true; drawActions(window.labfluxPage.last || {});
  note.textContent = what === "stop" ? "stopping… (as labflux stop: the run ramps the shaker down and off)" : "resuming…";
  try {
    const res = await fetch(`/api/runs/${encodeURIComponent(runId)}/${what}`, {
      method: "POST", credentials: "same-origin",
      headers: {"Content-Type": "application/json", "X-Labflux-Token": operatorToken}, body: "{}",
    });
    const body = await res.json().catch(() => ({}));
    if (!res.ok) note.textContent = `Not done: ${body.error || res.status}`;
    else if (what === "stop") note.textContent = `Stopped by ${body.by}: output ${body.state}. ${(body.lines || []).join(" · ")}`;
    else note.textContent = `Resumed (process ${body.pid}): ${body.command}`;
    window.labfluxPage.action = {what, status: res.status, body};
  } catch (err) {
    note.textContent = `Not done: ${err}`;
  }
  acting = false; drawActions(window.labfluxPage.last || {});
}

function drawFiles(r) {
  const base = `/runs/${encodeURIComponent(r.id)}/files/`;
  const link = (f) => el("a", {href: base + f.split("/").map(encodeURIComponent).join("/")}, f);
  document.getElementById("files").replaceChildren(...(r.files || []).map((f) => el("li", {}, link(f))));
  const finished = r.status !== "running";
  const box = document.getElementById("finished");
  box.hidden = !finished;
  if (!finished) return;
  const a = r.analysis || {figures: []};
  const parts = [];
  if (a.report) parts.push(el("p", {}, "labflux analyze's report: ", link(a.report)));
  else parts.push(el("p", {class: "note"}, `No analysis yet: labflux analyze ${r.id} writes its report and figures into the run's analysis/ folder.`));
  const figs = el("div", {class: "figures"});
  for (const f of a.figures) figs.append(el("img", {src: base + f.split("/").map(encodeURIComponent).join("/"), alt: f}));
  parts.push(figs);
  box.querySelector("#analysis").replaceChildren(...parts);
}

function draw(r) {
  drawState(r);
  if (r.status !== "unreadable") {
    drawCurrent(r.current);
    drawPoints(r.points || []);
    const log = document.getElementById("log");
    log.textContent = (r.log_tail || []).join("\n");
    log.scrollTop = log.scrollHeight;
    drawFiles(r);
  }
  drawOperator(r);
  drawActions(r);
  window.labfluxPage.last = r;
  if (!window.labfluxPage.updates) window.labfluxPage.firstDrawMs = performance.now();
  window.labfluxPage.updates += 1;
  window.labfluxPage.status = r.status;
}

document.addEventListener("DOMContentLoaded", () => {
  makePlots();
  window.labfluxPage.plots = plots;
  document.getElementById("confirm").addEventListener("click", confirmStep);
  document.getElementById("who").textContent = userName ? ` ${userName} · ${role}` : "";
  document.getElementById("stop").addEventListener("click",
    () => act("stop", "Stop this run now? The shaker is ramped down and switched off; the run can be resumed."));
  document.getElementById("resume").addEventListener("click",
    () => act("resume", "Resume this run from where it stopped?"));
  liveStream(`/api/runs/${encodeURIComponent(runId)}/stream`, draw);
});
