// The dashboard's data-quality section (templates/admin/_quality.html): reads its JSON twin
// (GET /api/v1/admin/studies/{slug}/quality) and renders check pass rates, flagged sessions
// and exclusions; excludes (POST …/exclusions) and re-includes (DELETE …/exclusions/{id})
// with the session's CSRF token in X-CSRF-Token. Plain JS, no dependencies.
(function () {
  "use strict";

  const root = document.getElementById("quality");
  if (!root) return;
  const el = (...args) => window.RDYN_ADMIN.el(...args);
  const part = (name) => root.querySelector(`[data-part="${name}"]`);
  const message = part("message");
  const POLL_MS = 10000;

  async function call(method, url, body) {
    const headers = { Accept: "application/json", "X-CSRF-Token": root.dataset.csrf || "" };
    if (body !== undefined) headers["Content-Type"] = "application/json";
    const response = await fetch(url, {
      method,
      headers,
      credentials: "same-origin",
      body: body === undefined ? undefined : JSON.stringify(body),
    });
    let data = null;
    try {
      data = response.status === 204 ? null : await response.json();
    } catch (err) {
      data = null;
    }
    if (!response.ok) {
      const detail = data && data.detail;
      const text = typeof detail === "string" ? detail : Array.isArray(detail) ? detail.map((d) => d.msg).join("; ") : `HTTP ${response.status}`;
      throw new Error(text);
    }
    return data;
  }

  function empty(body, columns, text) {
    body.replaceChildren();
    el("td", { colspan: columns, class: "muted" }, el("tr", {}, body), text);
  }

  function who(cell, id, externalId) {
    el("a", { href: `/admin/participants/${encodeURIComponent(id)}` }, cell, externalId || id.slice(0, 8));
  }

  function percent(value) {
    return value === null || value === undefined ? "–" : `${Math.round(value * 100)} %`;
  }

  function renderChecks(checks) {
    const body = part("checks");
    body.replaceChildren();
    for (const c of checks.attention) {
      const tr = el("tr", { "data-check": `attention-${c.check_index}` }, body);
      el("td", {}, tr, `Attention check ${c.check_index + 1}`);
      el("td", {}, tr, c.answered);
      el("td", {}, tr, c.passed);
      el("td", {}, tr, percent(c.pass_rate));
    }
    const comp = checks.comprehension;
    if (comp.answered) {
      const tr = el("tr", { "data-check": "comprehension" }, body);
      el("td", {}, tr, "Comprehension (first attempt / any)");
      el("td", {}, tr, comp.answered);
      el("td", {}, tr, `${comp.passed_first_attempt} / ${comp.passed}`);
      el("td", {}, tr, percent(comp.pass_rate));
    }
    if (!body.children.length) empty(body, 4, "No check answered yet.");
  }

  function renderFlagged(flagged) {
    const body = part("flagged");
    body.replaceChildren();
    for (const p of flagged) {
      const tr = el("tr", { "data-participant": p.participant_id }, body);
      who(el("td", {}, tr), p.participant_id, p.external_id);
      el("td", {}, tr, p.kind);
      el("td", {}, tr, p.phase);
      const cell = el("td", {}, tr);
      for (const f of p.flags) {
        const tag = el("span", { class: "tag tag-flag", title: `${f.detail || ""} (${f.at || ""})` }, cell, f.flag);
        tag.dataset.flag = f.flag;
        cell.append(" ", f.detail || "", " ");
      }
    }
    if (!flagged.length) empty(body, 4, "No flagged session.");
  }

  function renderExclusions(rows) {
    const body = part("exclusions");
    body.replaceChildren();
    for (const x of rows) {
      const tr = el("tr", { "data-participant": x.participant_id, "data-rule": x.rule }, body);
      who(el("td", {}, tr), x.participant_id, x.external_id);
      el("td", {}, tr, x.rule);
      el("td", {}, tr, x.reason);
      el("td", {}, tr, (x.created_at || "").slice(0, 16).replace("T", " ") + " UTC");
      el("td", {}, tr, x.created_by);
      const button = el("button", { type: "button", class: "button button-small button-secondary", "data-action": "re-include" }, el("td", {}, tr), "Re-include");
      button.addEventListener("click", () => reInclude(x.participant_id, button));
    }
    if (!rows.length) empty(body, 6, "Nobody is excluded.");
  }

  function fillParticipants() {
    const list = document.getElementById("exclude-participants");
    const seen = new Set();
    list.replaceChildren();
    for (const a of document.querySelectorAll('a[href^="/admin/participants/"]')) {
      const id = decodeURIComponent(a.getAttribute("href").split("/").pop());
      if (seen.has(id)) continue;
      seen.add(id);
      el("option", { value: id }, list, a.textContent);
    }
  }

  async function load() {
    try {
      const data = await call("GET", root.dataset.qualityUrl);
      renderChecks(data.checks);
      renderFlagged(data.flagged);
      renderExclusions(data.exclusions);
      fillParticipants();
    } catch (err) {
      message.textContent = `Could not load the data-quality summary: ${err.message}`;
    }
  }

  async function reInclude(id, button) {
    button.disabled = true;
    try {
      await call("DELETE", `${root.dataset.exclusionsUrl}/${encodeURIComponent(id)}`);
      message.textContent = `Re-included ${id}.`;
    } catch (err) {
      message.textContent = err.message;
    }
    await load();
  }

  part("exclude-form").addEventListener("submit", async (event) => {
    event.preventDefault();
    const form = event.target;
    const body = { participant_id: form.participant_id.value.trim(), reason: form.reason.value };
    try {
      const done = await call("POST", root.dataset.exclusionsUrl, body);
      // the server says whether this reopened a recruitment place (target size, quotas)
      message.textContent = (done && done.recruitment && done.recruitment.message) || `Excluded ${body.participant_id}.`;
      form.reset();
    } catch (err) {
      message.textContent = err.message;
    }
    await load();
  });

  load();
  setInterval(load, POLL_MS);
})();
