// The participant page: joins the study, then renders whatever GET /participant/state says
// (docs/participant-api.md). The server is authoritative; this file only shows the current
// step and posts what the participant did. Views live in views.js.

(function () {
  "use strict";

  const { Api, ApiError, views } = window.RDYN;
  const body = document.body;
  const slug = body.dataset.studySlug;
  const clipSpeed = Number(body.dataset.clipSpeed) > 0 ? Number(body.dataset.clipSpeed) : 1;
  const app = document.getElementById("app");
  const bannerEl = document.getElementById("banner");
  const progressEl = document.getElementById("progress");

  const params = Object.fromEntries(new URLSearchParams(window.location.search));
  const externalId = params.PROLIFIC_PID || params.workerId || null;
  // One token per study and recruiter id, so a new link in the same tab is a new participant.
  const tokenKey = `rdyn:token:${slug}:${externalId || ""}`;

  const banner = {
    reconnecting(on) {
      if (on) showBanner("Reconnecting… your answers are kept and will be sent.", "warning");
      else hideBanner();
    },
  };
  const api = new Api(body.dataset.api || "/api/v1", banner);

  let view = null; // the current view: {destroy()}
  let renderedKey = null;
  // A reload restarts the step's clips: the first trial shown after it logs a "reload" event.
  const navigation = (performance.getEntriesByType && performance.getEntriesByType("navigation")[0]) || null;
  let reloaded = Boolean(navigation && navigation.type === "reload");
  // Leaving (Back, closing the tab) while a session is in progress asks first; the end pages
  // and the consent page do not.
  const NO_WARNING = new Set(["consent", "declined", "done", "screened_out", "timed_out"]);
  let inProgress = false;
  window.addEventListener("beforeunload", (event) => {
    if (!inProgress) return;
    event.preventDefault();
    event.returnValue = ""; // older browsers need a value to ask
  });

  function showBanner(text, kind, action) {
    bannerEl.replaceChildren();
    bannerEl.className = `banner banner-${kind}`;
    const span = document.createElement("span");
    span.textContent = text;
    bannerEl.appendChild(span);
    if (action) {
      const button = document.createElement("button");
      button.type = "button";
      button.className = "button button-small";
      button.textContent = action.label;
      button.addEventListener("click", action.onClick);
      bannerEl.appendChild(button);
    }
    bannerEl.hidden = false;
  }

  function hideBanner() {
    bannerEl.hidden = true;
    bannerEl.replaceChildren();
  }

  function storeToken(token) {
    api.token = token;
    try {
      sessionStorage.setItem(tokenKey, token);
    } catch (err) {
      // Private mode without storage: the participant cookie still identifies us.
    }
  }

  async function join() {
    const data = await api.json("POST", `/studies/${encodeURIComponent(slug)}/participants`, {
      external_id: externalId,
      params,
    });
    storeToken(data.token);
  }

  // Call the API as the participant; a 401 (token unknown or expired) joins again once, which
  // resumes the same participant through the external id or the cookie.
  async function call(method, path, payload) {
    try {
      return await api.json(method, path, payload);
    } catch (err) {
      if (!(err instanceof ApiError) || err.status !== 401) throw err;
      await join();
      return api.json(method, path, payload);
    }
  }

  function stepKey(state) {
    const s = state.step || {};
    const attempt = s.comprehension ? s.comprehension.attempt : undefined;
    return JSON.stringify([state.phase, s.kind, s.query_index, s.subquery, s.item_index, s.check_index, attempt]);
  }

  function renderProgress(state) {
    const step = state.step || {};
    const p = state.progress || { done: 0, total: 0 };
    let text = null;
    if (step.kind === "subquery") {
      const most = p.at_most ? "at most " : "";  // the stopping rule may end learning sooner
      text = `Query ${step.query_index + 1} of ${most}${p.total} · part ${step.subquery}`;
    } else if (step.kind === "rating") {
      text = `Rating ${step.item_index + 1} of ${p.total}`;
    } else if (step.kind === "practice") {
      text = "Practice question";
    } else if (step.kind === "check") {
      text = "Check question";
    }
    progressEl.hidden = text === null;
    if (text === null) return;
    const fraction = p.total > 0 ? Math.min(1, p.done / p.total) : 0;
    const track = progressEl.querySelector(".study-progress-track");
    track.setAttribute("aria-valuemax", String(p.total));
    track.setAttribute("aria-valuenow", String(p.done));
    track.setAttribute("aria-valuetext", text);
    progressEl.querySelector(".study-progress-fill").style.width = `${(fraction * 100).toFixed(1)}%`;
    progressEl.querySelector(".study-progress-text").textContent = text;
  }

  function render(state) {
    const key = stepKey(state);
    if (key === renderedKey && view) {
      // The same step again (e.g. a retried answer): keep the view, let the participant go on.
      if (view.enable) view.enable();
      return;
    }
    if (view) view.destroy();
    renderedKey = key;
    const step = state.step || { kind: state.phase };
    body.dataset.phase = state.phase;
    inProgress = !NO_WARNING.has(state.phase) && !NO_WARNING.has(step.kind);
    body.dataset.leaveWarning = inProgress ? "on" : "off";
    renderProgress(state);
    app.replaceChildren();
    const make = views[step.kind];
    if (!make) {
      showBanner(`Unknown step "${step.kind}". Please reload the page.`, "error");
      view = null;
      return;
    }
    view = make(app, step, { act, clipSpeed, state, reloaded });
    reloaded = false;
    window.scrollTo(0, 0);
  }

  // Post an action and render the state it returns. A 409 (out of turn, or already answered
  // differently, e.g. in another tab) re-reads the state; other errors show their message.
  async function act(method, path, payload) {
    try {
      const state = await call(method, path, payload);
      hideBanner();
      render(state);
      return true;
    } catch (err) {
      // A 422 to leaving the instructions means a retried request already left them (the
      // practice question now needs a choice): show the state as it is.
      const leftAlready = err instanceof ApiError && err.status === 422 && path === "/participant/advance" && !(payload && payload.choice);
      if ((err instanceof ApiError && err.status === 409) || leftAlready) {
        renderedKey = null;
        await loadState();
        return false;
      }
      fail(err);
      return false;
    }
  }

  function fail(err) {
    const message = err instanceof ApiError ? err.message : "Something went wrong.";
    showBanner(message, "error", {
      label: "Try again",
      onClick: () => {
        renderedKey = null;
        loadState();
      },
    });
    if (view && view.enable) view.enable();
  }

  async function loadState() {
    try {
      render(await call("GET", "/participant/state"));
      hideBanner();
    } catch (err) {
      fail(err);
    }
  }

  async function start() {
    let token = null;
    try {
      token = sessionStorage.getItem(tokenKey);
    } catch (err) {
      token = null;
    }
    try {
      if (token) api.token = token;
      else await join();
    } catch (err) {
      app.replaceChildren();
      if (err instanceof ApiError && UNAVAILABLE[err.status]) unavailable(err);
      else fail(err);
      return;
    }
    await loadState();
  }

  // A paused study takes no new participants (403), a closed one nobody (410): say so on the
  // page, as the server's page for /s/{slug} does, instead of an error banner.
  const UNAVAILABLE = { 403: "This study is paused", 410: "This study has closed" };

  function unavailable(err) {
    const section = document.createElement("section");
    section.className = "panel study-unavailable";
    section.dataset.status = err.status === 403 ? "paused" : "closed";
    const title = document.createElement("h1");
    title.textContent = UNAVAILABLE[err.status];
    const text = document.createElement("p");
    text.textContent = err.message;
    section.append(title, text);
    app.replaceChildren(section);
  }

  start();
})();
