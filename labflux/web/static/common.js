"use strict";
// Helpers shared by the pages of labflux serve: words for numbers, and the live stream.

function hms(s) {
  if (s === null || s === undefined || !isFinite(s)) return "?";
  s = Math.round(s);
  const h = Math.floor(s / 3600), m = Math.floor((s % 3600) / 60), sec = s % 60;
  const pad = (x) => String(x).padStart(2, "0");
  return h ? `${h}:${pad(m)}:${pad(sec)}` : `${m}:${pad(sec)}`;
}

function utcText(iso) {
  if (!iso) return "–";
  const d = new Date(iso);
  return isNaN(d) ? iso : d.toISOString().replace("T", " ").replace(/\.\d+Z$/, "Z");
}

function localText(iso) {
  if (!iso) return "–";
  const d = new Date(iso);
  return isNaN(d) ? iso : d.toLocaleString();
}

function el(tag, attrs, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (k === "class") e.className = v; else e.setAttribute(k, v);
  }
  for (const c of children) e.append(c instanceof Node ? c : document.createTextNode(c === null || c === undefined ? "" : String(c)));
  return e;
}

// Numbers as precise as they are: a frequency to 3 significant digits (9.57, 95.7, 400 Hz), a
// value of a few decimals trimmed (10 s, 12.5 s), "–" for none.
function hz(x) {
  if (x === null || x === undefined || !isFinite(x)) return "–";
  return x.toFixed(Math.abs(x) >= 100 ? 0 : Math.abs(x) >= 10 ? 1 : 2);
}

function num(x, decimals) {
  if (x === null || x === undefined || !isFinite(x)) return "–";
  return String(Number(x.toFixed(decimals === undefined ? 3 : decimals)));
}

function fmt(x, digits) { return x === null || x === undefined || !isFinite(x) ? "–" : x.toFixed(digits); }

// A status as a CSS class: the known ones, else one word.
function statusClass(status) {
  return String(status || "").replace(/[^a-z]+/gi, "-");
}

function progressText(r) {
  // the server's fraction (labtime.progress_fraction): 100 % once the run is complete, never before
  const pct = r.progress !== null && r.progress !== undefined ? ` (${Math.floor(100 * r.progress)} %)` : "";
  return `${hms(r.lab_done_s)} of ${hms(r.lab_estimate_s)}${pct}`;
}

function etaText(r) {
  if (r.status === "complete") return "done";
  if (r.status !== "running") return "not running";
  return hms(r.eta_s);
}

function flagText(flags) {
  if (!flags || !flags.length) return "";
  const by = {};
  for (const f of flags) by[f.why] = (by[f.why] || 0) + 1;
  return Object.entries(by).map(([why, n]) => `${n} ${why}`).join(", ");
}

// Server-sent events from url: onData(parsed JSON) for each message; the element #live says
// whether the page is connected (the browser reconnects by itself).
function liveStream(url, onData) {
  const live = document.getElementById("live");
  const source = new EventSource(url);
  source.onopen = () => { live.textContent = "live"; live.classList.add("on"); };
  source.onerror = () => { live.textContent = "reconnecting…"; live.classList.remove("on"); };
  source.onmessage = (ev) => {
    live.textContent = "live"; live.classList.add("on");
    onData(JSON.parse(ev.data));
  };
  return source;
}
