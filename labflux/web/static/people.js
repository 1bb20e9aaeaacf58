"use strict";
// The list page's panels for the people of a campaign: each campaign's runs and its timetable of
// visits (/api/campaigns), and the queue (/api/queue), whose files an admin starts from here.

const peopleToken = (document.querySelector('meta[name="labflux-operator-token"]') || {}).content || "";
const peopleRole = (document.querySelector('meta[name="labflux-role"]') || {}).content || "observer";
const isAdmin = peopleRole === "admin" && peopleToken !== "";
window.labfluxPeople = {campaigns: null, queue: null, action: null};

async function post(url, body) {
  const res = await fetch(url, {
    method: "POST", credentials: "same-origin",
    headers: {"Content-Type": "application/json", "X-Labflux-Token": peopleToken}, body: JSON.stringify(body || {}),
  });
  const answer = await res.json().catch(() => ({}));
  window.labfluxPeople.action = {url, status: res.status, body: answer};
  return [res, answer];
}

function campaignBox(c) {
  const box = el("div", {class: "campaign", "data-campaign": c.id});
  box.append(el("h3", {}, `${c.name || c.id} · `, el("span", {class: `status ${statusClass(c.status)}`}, c.status)));
  if (c.error) box.append(el("p", {class: "note"}, c.error));
  const list = el("ol", {class: "campaign-runs"});
  for (const r of c.runs || []) {
    const name = r.run_id ? el("a", {href: `/runs/${encodeURIComponent(r.run_id)}`}, r.run_id) : r.protocol;
    list.append(el("li", {"data-status": r.status}, name, ` · ${r.status}`));
  }
  box.append(list);
  const t = c.timetable;
  if (t) {
    box.append(el("p", {}, t.campaign || ""));
    const lines = [...(t.runs || []), "", ...(t.visits || []), "", t.summary || ""];
    box.append(el("pre", {class: "timetable"}, lines.join("\n").trim()));
  } else {
    box.append(el("p", {class: "note"}, "No timetable of visits: the campaign started before labflux wrote one."));
  }
  if (c.resume_command && isAdmin) {
    const button = el("button", {type: "button", class: "resume-campaign"}, "Resume the campaign");
    const note = el("p", {class: "note"});
    button.addEventListener("click", async () => {
      if (!window.confirm(`Resume campaign ${c.id}?`)) return;
      button.disabled = true;
      const [res, body] = await post(`/api/campaigns/${encodeURIComponent(c.id)}/resume`);
      note.textContent = res.ok ? `Resumed (process ${body.pid})` : `Not resumed: ${body.error || res.status}`;
      button.disabled = false;
    });
    box.append(button, note);
  } else if (c.resume_command) {
    box.append(el("p", {class: "note"}, `Resume it with: ${c.resume_command}`));
  }
  return box;
}

function queueRow(q) {
  const tr = el("tr", {"data-queued": q.name});
  const state = q.started ? `started by ${q.started.by} at ${utcText(q.started.utc)}` : "queued";
  const cell = el("td", {});
  if (isAdmin && !q.started && q.kind !== "unreadable") {
    const button = el("button", {type: "button", class: "start"}, "Start");
    button.addEventListener("click", async () => {
      if (!window.confirm(`Start ${q.name} on the rig now?`)) return;
      button.disabled = true;
      const [res, body] = await post("/api/queue/start", {name: q.name});
      document.getElementById("queue-note").textContent =
        res.ok ? `Started ${body.started} (process ${body.pid}); its output: ${body.log}` : `Not started: ${body.error || res.status}`;
      refreshPeople();
    });
    cell.append(button);
  }
  tr.append(el("td", {}, q.name), el("td", {}, q.kind), el("td", {}, state), cell);
  return tr;
}

async function refreshPeople() {
  try {
    const [c, q] = await Promise.all([fetch("/api/campaigns"), fetch("/api/queue")]);
    const campaigns = (await c.json()).campaigns || [], queue = (await q.json()).queue || [];
    document.getElementById("campaigns").hidden = campaigns.length === 0;
    document.getElementById("campaign-list").replaceChildren(...campaigns.map(campaignBox));
    document.getElementById("queue").hidden = queue.length === 0;
    document.querySelector("#queue-table tbody").replaceChildren(...queue.map(queueRow));
    window.labfluxPeople.campaigns = campaigns; window.labfluxPeople.queue = queue;
  } catch (err) {
    // the list's own stream says when the server is gone
  }
}

document.addEventListener("DOMContentLoaded", () => {
  refreshPeople();
  setInterval(refreshPeople, 10000);
});
