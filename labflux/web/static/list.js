"use strict";
// The list of runs (/), updated in place from /api/stream. On a phone each run is a card of
// its status and key numbers (the cells' data-label names them; style.css).

function renderRuns(runs) {
  const body = document.querySelector("#runs tbody");
  const rows = runs.slice().sort((a, b) => String(b.started_utc || "").localeCompare(String(a.started_utc || "")));
  body.replaceChildren(...rows.map((r) => (r.stray ? strayRow(r) : runRow(r))));
  document.getElementById("empty").hidden = runs.length > 0;
  // for the browser tests and the cost figures: when the list was first drawn
  if (!window.labfluxList) window.labfluxList = {firstDrawMs: performance.now(), rows: runs.length};
}

function runRow(r) {
  const tr = el("tr", {"data-run": r.id});
  const link = el("a", {href: `/runs/${encodeURIComponent(r.id)}`}, r.id);
  const status = el("span", {class: `status ${statusClass(r.status)}`}, r.status);
  const waiting = r.operator_waiting ? " · operator step waiting" : "";
  const reason = r.reason ? ` (${r.reason})` : (r.error ? ` (${r.error})` : "");
  tr.append(
    el("td", {class: "run-id"}, link),
    el("td", {class: "wrap", "data-label": "protocol"}, r.protocol || ""),
    el("td", {class: "wide-only"}, r.backend || ""),
    el("td", {class: "run-status", "data-label": "status"}, status, reason + waiting),
    el("td", {class: "num", "data-label": "repeats done"},
       r.n_acquisitions !== undefined ? `${r.acquisitions_done}/${r.n_acquisitions}` : ""),
    el("td", {class: "num", "data-label": "lab time"}, r.lab_estimate_s !== undefined ? progressText(r) : ""),
    el("td", {class: "num", "data-label": "ETA"}, r.status ? etaText(r) : ""),
    el("td", {class: "wrap started", "data-label": "started"}, utcText(r.started_utc),
       el("span", {class: "sub"}, localText(r.started_utc))),
    el("td", {class: "flagged", "data-label": "flagged"}, flagText(r.flagged) || "none"));
  return tr;
}

function strayRow(r) {
  // a folder with a manifest whose name is no run id: named, not linked (the server does not serve it)
  const tr = el("tr", {class: "stray"});
  tr.append(el("td", {class: "run-id"}, r.id), el("td", {class: "wide-only"}), el("td", {class: "wide-only"}),
    el("td", {class: "run-status", "data-label": "status"}, el("span", {class: "status stray"}, r.status),
       ` (${r.reason})`),
    el("td", {class: "wide-only"}), el("td", {class: "wide-only"}), el("td", {class: "wide-only"}),
    el("td", {class: "wide-only"}), el("td", {class: "wide-only"}));
  return tr;
}

liveStream("/api/stream", (msg) => renderRuns(msg.runs));
