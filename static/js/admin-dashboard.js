// Live study dashboard: polls the page's JSON twin (body[data-json]) and redraws the counts, the
// participant tables (real, pilot, simulated) and the monitoring panel; runs a dry run (POST,
// then polls the job) and shows its r table.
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
    const note = box.querySelector('[data-count-note="completed_excluded"]');
    if (note) {
      const n = group.counts.completed_excluded || 0;
      note.textContent = `(${n} excluded)`;
      note.hidden = !n;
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
      el("td", { colspan: 7, class: "muted" }, el("tr", {}, body), "None yet.");
      return;
    }
    for (const p of group.participants) {
      const attrs = { "data-state": p.state };
      if (p.excluded) attrs["data-excluded"] = p.exclusion.rule;
      const tr = el("tr", attrs, body);
      const who = el("td", {}, tr);
      el("a", { href: `/admin/participants/${encodeURIComponent(p.id)}` }, who, p.external_id || p.id.slice(0, 8));
      if (p.simulated) {
        who.append(" ");
        el("span", { class: "tag tag-simulated" }, who, "simulated");
      }
      if (p.pilot) {
        who.append(" ");
        el("span", { class: "tag tag-pilot" }, who, "pilot");
      }
      el("td", {}, tr, p.condition || "–");
      el("span", { class: `state state-${p.state}` }, el("td", {}, tr), p.state.replace("_", " "));
      el("td", {}, tr, p.phase);
      el("td", {}, tr, `${p.last_seen_minutes} min ago`);
      el("time", { datetime: p.created_at }, el("td", {}, tr), `${p.created_at.slice(0, 16).replace("T", " ")} UTC`);
      const excluded = el("td", {}, tr);
      if (p.excluded) {
        const rule = p.exclusion.rule;
        el("span", { class: "state state-declined tag-excluded", title: `${rule}: ${p.exclusion.reason}` }, excluded,
          `excluded: ${rule.replaceAll("_", " ")}`);
      } else {
        excluded.textContent = "–";
      }
    }
  }

  function status(parent, cls, text) {
    el("span", { class: `state ${cls}` }, parent, text);
  }

  function renderMonitoring(m) {
    const panel = document.getElementById("monitoring");
    if (!panel || !m) return;
    for (const key of ["n_stuck", "n_idle", "n_slow_items"]) {
      const span = panel.querySelector(`[data-stat="${key}"]`);
      if (span) span.textContent = String(m[key]);
    }
    const active = panel.querySelector("table.monitoring-table tbody");
    active.replaceChildren();
    if (!m.active.length) el("td", { colspan: 7, class: "muted" }, el("tr", {}, active), "Nobody is in the study right now.");
    for (const a of m.active) {
      const tr = el("tr", { "data-stuck": a.stuck ? "true" : "false", "data-status": a.stuck ? "stuck" : a.alive ? "alive" : "idle" }, active);
      el("a", { href: `/admin/participants/${encodeURIComponent(a.id)}` }, el("td", {}, tr), a.external_id || a.id.slice(0, 8));
      for (const v of [a.kind, a.condition || "–", a.step, seconds(a.seconds_in_step), `${seconds(a.seconds_since_seen)} ago`]) {
        el("td", {}, tr, v);
      }
      const cell = el("td", {}, tr);
      if (a.stuck) status(cell, "state-abandoned", "stuck");
      else if (a.alive) status(cell, "state-in_progress", "on the page");
      else status(cell, "", "idle");
      if (a.slow_items) {
        cell.append(" ");
        el("span", { class: "state state-declined", "data-slow-items": a.slow_items }, cell, `${a.slow_items} slow item${a.slow_items > 1 ? "s" : ""}`);
      }
    }
    const slow = panel.querySelector("table.slow-items-table tbody");
    if (slow) {
      slow.replaceChildren();
      if (!m.slow_items.length) {
        el("td", { colspan: 3, class: "muted" }, el("tr", {}, slow), `None: every rating item was planned within ${m.slow_item_seconds} s.`);
      }
      for (const item of m.slow_items) {
        const tr = el("tr", { "data-item": item.item_index }, slow);
        const who = el("td", {}, tr);
        el("a", { href: `/admin/participants/${encodeURIComponent(item.participant_id)}` }, who, item.external_id || item.participant_id.slice(0, 8));
        el("td", {}, tr, item.item_index + 1);
        el("td", {}, tr, seconds(item.seconds));
      }
    }
    const total = panel.querySelector('[data-funnel="total"]');
    if (total) total.textContent = String(m.funnel.total);
    const funnel = panel.querySelector("table.funnel-table tbody");
    funnel.replaceChildren();
    for (const s of m.funnel.steps) {
      const tr = el("tr", { "data-step": s.step }, funnel);
      el("td", {}, tr, s.step);
      el("td", {}, tr, s.reached);
      const share = el("td", {}, tr);
      const pct = `${Math.round(100 * s.fraction)} %`;
      el("progress", { max: Math.max(m.funnel.total, 1), value: s.reached }, share, pct);
      share.append(` ${pct}`);
    }
    for (const [o, n] of Object.entries(m.funnel.outcomes)) {
      const span = panel.querySelector(`[data-outcome="${o}"]`);
      if (span) span.textContent = String(n);
    }
    const workers = panel.querySelector("table.workers-table tbody");
    workers.replaceChildren();
    if (!m.workers.length) el("td", { colspan: 6, class: "muted" }, el("tr", {}, workers), "No heartbeat yet.");
    for (const w of m.workers) {
      const tr = el("tr", { "data-alive": w.alive ? "true" : "false" }, workers);
      el("td", {}, tr, w.server);
      el("td", {}, tr, w.role);
      const alive = el("td", {}, tr);
      if (w.alive) status(alive, "state-completed", "alive");
      else status(alive, "state-declined", "not seen");
      el("td", {}, tr, w.queue_length);
      const last = el("td", {}, tr);
      if (w.last_item_at) el("time", { datetime: w.last_item_at }, last, `${w.last_item_at.slice(11, 19)} UTC`);
      else last.textContent = "–";
      el("td", {}, tr, `${seconds(w.seconds_since_seen)} ago`);
    }
    for (const key of ["study_last_24h", "study_total", "last_24h", "total"]) {
      const span = panel.querySelector(`[data-errors="${key}"]`);
      if (span) span.textContent = String(m.errors[key]);
    }
    const here = m.errors.this_process; // storage failures of this server process (a full disk)
    const storage = panel.querySelector('[data-monitoring="storage"]');
    if (storage && here) {
      const last = here.last_storage_failure;
      const values = {
        storage_failures: here.storage_failures,
        cause: last ? last.cause : "–",
        at: last ? last.at.slice(11, 19) : "–",
        waiting: here.waiting,
      };
      for (const [key, value] of Object.entries(values)) {
        const span = storage.querySelector(`[data-storage="${key}"]`);
        if (span) span.textContent = String(value);
      }
      storage.hidden = !here.storage_failures && !here.waiting;
      storage.className = here.storage_failures ? "notice" : "muted";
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

  // The recruitment panel's target line (templates/admin/_recruitment.html): completions
  // (finished, not excluded), the finished-but-excluded beside them, places held, full.
  function renderTarget(target) {
    const line = document.querySelector("p.target-progress");
    if (!line || !target) return;
    const set = (key, text, shown) => {
      const span = line.querySelector(`[data-target="${key}"]`);
      if (!span) return;
      if (text !== null) span.textContent = text;
      span.hidden = !shown;
    };
    const completed = document.getElementById("target-completed");
    if (completed) completed.textContent = String(target.completed);
    set("completed_excluded", ` (${target.completed_excluded} excluded)`, target.completed_excluded > 0);
    set("active", String(target.active), true);
    set("full", null, target.full);
    line.dataset.full = target.full ? "true" : "false";
    const quotas = document.querySelector("table.quota-table tbody");
    if (!quotas) return;
    quotas.replaceChildren();
    for (const c of target.conditions) {
      const tr = el("tr", {}, quotas);
      for (const v of [c.condition, c.completed, c.active, c.quota || "none"]) el("td", {}, tr, v);
    }
  }

  async function refresh(url) {
    try {
      const response = await fetch(url, { headers: { Accept: "application/json" }, credentials: "same-origin" });
      if (!response.ok) throw new Error(`HTTP ${response.status}`);
      const data = await response.json();
      for (const kind of ["real", "pilot", "simulated"]) {
        if (!data[kind]) continue;
        renderCounts(kind, data[kind]);
        renderParticipants(kind, data[kind]);
      }
      renderConditions(data.conditions);
      renderTarget(data.target);
      renderMonitoring(data.monitoring);
      document.getElementById("refresh-note").textContent = `Updated ${data.generated_at.slice(11, 19)} UTC`;
    } catch (error) {
      document.getElementById("refresh-note").textContent = `Could not refresh (${error.message}); retrying.`;
    }
  }

  function rTable(result, parent) {
    const table = el("table", { class: "data-table r-table" }, parent);
    const head = el("tr", {}, el("thead", {}, table));
    for (const h of ["queries", "participants", ...result.labels.map((l) => `r ${l}`), "naming certainty"]) el("th", {}, head, h);
    const body = el("tbody", {}, table);
    for (const row of result.mean_r) {
      const tr = el("tr", {}, body);
      el("td", {}, tr, row.iteration);
      el("td", {}, tr, row.participants);
      for (const l of result.labels) el("td", {}, tr, Number(row[`r_${l}`]).toFixed(3));
      el("td", {}, tr, row.naming_certainty == null ? "–" : Number(row.naming_certainty).toFixed(2));
    }
    const t = result.timing;
    if (t && t.n) {
      el("p", { class: "muted" }, parent,
        `Server time per answer: median ${(t.median * 1000).toFixed(0)} ms, p90 ${(t.p90 * 1000).toFixed(0)} ms (${window.RDYN_ADMIN.count(t.n, "answer")}).`);
    }
    const groups = result.by_condition || [];
    if (groups.length > 1) conditionTables(result, groups, parent);
  }

  function conditionTables(result, groups, parent) {
    el("h3", {}, parent, "Per condition");
    const table = el("table", { class: "data-table r-condition-table" }, parent);
    const head = el("tr", {}, el("thead", {}, table));
    for (const h of ["condition", "participants", "queries", ...result.labels.map((l) => `r ${l}`), "median time / answer"]) {
      el("th", {}, head, h);
    }
    const body = el("tbody", {}, table);
    for (const g of groups) {
      const median = g.timing && g.timing.n ? `${(g.timing.median * 1000).toFixed(0)} ms` : "–";
      for (const row of g.mean_r) {
        const tr = el("tr", { "data-condition": g.condition }, body);
        for (const v of [g.condition, row.participants, row.iteration]) el("td", {}, tr, v);
        for (const l of result.labels) el("td", {}, tr, Number(row[`r_${l}`]).toFixed(3));
        el("td", {}, tr, median);
      }
    }
  }

  async function pollJob(url, status) {
    const response = await fetch(url, { credentials: "same-origin" });
    const job = await response.json();
    if (!response.ok) throw new Error(job.detail || `HTTP ${response.status}`);
    status.replaceChildren();
    if (job.status === "running") {
      el("p", { "data-job": "running" }, status, `Dry run running: ${job.done} of ${window.RDYN_ADMIN.count(job.n, "simulated participant")} done…`);
      window.setTimeout(() => pollJob(url, status).catch((e) => fail(status, e)), JOB_POLL_MS);
    } else if (job.status === "done") {
      el("p", { "data-job": "done" }, status, `Dry run done: ${window.RDYN_ADMIN.count(job.n, `${job.user} participant`)}. Mean r against the ground truths:`);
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
