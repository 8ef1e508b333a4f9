// Live study dashboard: polls the page's JSON twin (body[data-json]) and redraws the counts and
// participant tables; runs a dry run (POST, then polls the job) and shows its r table.
(function () {
  "use strict";

  const POLL_MS = 5000;
  const JOB_POLL_MS = 1000;
  const STATES = ["started", "in_progress", "completed", "declined", "abandoned"];
  const el = (...args) => window.RDYN_ADMIN.el(...args);

  function seconds(value) {
    if (value === null || value === undefined) return "–";
    return value >= 120 ? `${(value / 60).toFixed(1)} min` : `${value.toFixed(1)} s`;
  }

  function renderCounts(kind, group) {
    const box = document.querySelector(`dl.counts[data-group="${kind}"]`);
    if (!box) return;
    for (const state of STATES) {
      const dd = box.querySelector(`[data-count="${state}"]`);
      if (dd) dd.textContent = String(group.counts[state]);
    }
    for (const key of ["median_seconds_per_query", "median_seconds_total"]) {
      const dd = box.querySelector(`[data-stat="${key}"]`);
      if (dd) dd.textContent = seconds(group[key]);
    }
  }

  function renderParticipants(kind, group) {
    const body = document.querySelector(`table.participants-table[data-group="${kind}"] tbody`);
    if (!body) return;
    body.replaceChildren();
    if (!group.participants.length) {
      el("td", { colspan: 6, class: "muted" }, el("tr", {}, body), "None yet.");
      return;
    }
    for (const p of group.participants) {
      const tr = el("tr", { "data-state": p.state }, body);
      const who = el("td", {}, tr);
      el("a", { href: `/admin/participants/${encodeURIComponent(p.id)}` }, who, p.external_id || p.id.slice(0, 8));
      if (p.simulated) {
        who.append(" ");
        el("span", { class: "tag tag-simulated" }, who, "simulated");
      }
      el("td", {}, tr, p.condition || "–");
      el("span", { class: `state state-${p.state}` }, el("td", {}, tr), p.state.replace("_", " "));
      el("td", {}, tr, p.phase);
      el("td", {}, tr, `${p.last_seen_minutes} min ago`);
      el("time", { datetime: p.created_at }, el("td", {}, tr), `${p.created_at.slice(0, 16).replace("T", " ")} UTC`);
    }
  }

  function renderConditions(rows) {
    const body = document.querySelector("table.condition-table tbody");
    if (!body) return;
    body.replaceChildren();
    for (const c of rows) {
      const tr = el("tr", {}, body);
      for (const v of [c.condition, c.completed, c.active, c.all]) el("td", {}, tr, v);
    }
  }

  async function refresh(url) {
    try {
      const response = await fetch(url, { headers: { Accept: "application/json" }, credentials: "same-origin" });
      if (!response.ok) throw new Error(`HTTP ${response.status}`);
      const data = await response.json();
      renderCounts("real", data.real);
      renderCounts("simulated", data.simulated);
      renderParticipants("real", data.real);
      renderParticipants("simulated", data.simulated);
      renderConditions(data.conditions);
      document.getElementById("refresh-note").textContent = `Updated ${data.generated_at.slice(11, 19)} UTC`;
    } catch (error) {
      document.getElementById("refresh-note").textContent = `Could not refresh (${error.message}); retrying.`;
    }
  }

  function rTable(result, parent) {
    const table = el("table", { class: "data-table r-table" }, parent);
    const head = el("tr", {}, el("thead", {}, table));
    for (const h of ["queries", "participants", ...result.labels.map((l) => `r ${l}`)]) el("th", {}, head, h);
    const body = el("tbody", {}, table);
    for (const row of result.mean_r) {
      const tr = el("tr", {}, body);
      el("td", {}, tr, row.iteration);
      el("td", {}, tr, row.participants);
      for (const l of result.labels) el("td", {}, tr, Number(row[`r_${l}`]).toFixed(3));
    }
    const t = result.timing;
    if (t && t.n) {
      el("p", { class: "muted" }, parent,
        `Server time per answer: median ${(t.median * 1000).toFixed(0)} ms, p90 ${(t.p90 * 1000).toFixed(0)} ms (${t.n} answers).`);
    }
  }

  async function pollJob(url, status) {
    const response = await fetch(url, { credentials: "same-origin" });
    const job = await response.json();
    if (!response.ok) throw new Error(job.detail || `HTTP ${response.status}`);
    status.replaceChildren();
    if (job.status === "running") {
      el("p", { "data-job": "running" }, status, `Dry run running: ${job.done} of ${job.n} simulated participants done…`);
      window.setTimeout(() => pollJob(url, status).catch((e) => fail(status, e)), JOB_POLL_MS);
    } else if (job.status === "done") {
      el("p", { "data-job": "done" }, status, `Dry run done: ${job.n} ${job.user} participants. Mean r against the ground truths:`);
      rTable(job.result, status);
    } else {
      el("p", { class: "form-error", "data-job": "failed" }, status, `Dry run failed: ${job.error}`);
    }
  }

  function fail(status, error) {
    status.replaceChildren();
    el("p", { class: "form-error" }, status, `Dry run: ${error.message}`);
  }

  function setUpDryRun() {
    const form = document.getElementById("dry-run-form");
    const status = document.getElementById("dry-run-status");
    if (!form || !status) return;
    form.addEventListener("submit", async (event) => {
      event.preventDefault();
      const button = form.querySelector("button[type=submit]");
      button.disabled = true;
      try {
        const response = await fetch(form.action, { method: "POST", body: new FormData(form), credentials: "same-origin" });
        const job = await response.json();
        if (!response.ok) throw new Error(job.detail || `HTTP ${response.status}`);
        await pollJob(job.status_url, status);
      } catch (error) {
        fail(status, error);
      } finally {
        button.disabled = false;
      }
    });
  }

  document.addEventListener("DOMContentLoaded", () => {
    const url = document.body.dataset.json;
    if (url) window.setInterval(() => refresh(url), POLL_MS);
    setUpDryRun();
  });
})();
