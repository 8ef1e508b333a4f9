// The participant page's heartbeat (docs/participant-api.md "Heartbeat"): while the page is
// open and visible, POST /participant/heartbeat every `data-seconds` of this script's tag
// (RDYN_PAGE_HEARTBEAT_SECONDS, default 20 s), and once at each visibility change. The server
// only stamps the participant's last-seen time, so monitoring can tell a participant watching
// a clip (alive) from one whose page is gone (idle after 90 s without a request).
//
// Same conventions as api.js (base from body's data-api, the participant's Bearer token from
// sessionStorage, else their cookie; same-origin credentials, no caching), but nothing is
// retried and nothing is shown: a lost beat is simply replaced by the next one. Exposes
// window.RDYN.heartbeat {sent, lastStatus, stopped} for checking it.

(function () {
  "use strict";

  const DEFAULT_SECONDS = 20;
  // the session is over or the study is gone: beating on would only add requests
  const STOP_STATUS = new Set([404, 410]);

  const script = document.currentScript || document.querySelector('script[src$="/heartbeat.js"]');
  const wanted = Number(script && script.dataset.seconds);
  const periodMs = 1000 * (wanted > 0 ? wanted : DEFAULT_SECONDS);
  const body = document.body;
  const base = (body.dataset.api || "/api/v1").replace(/\/+$/, "");
  const slug = body.dataset.studySlug || "";
  const params = new URLSearchParams(window.location.search);
  const externalId = params.get("PROLIFIC_PID") || params.get("workerId") || "";
  const tokenKey = `rdyn:token:${slug}:${externalId}`; // participant.js stores it there

  const state = { sent: 0, lastStatus: null, stopped: false };
  let timer = null;

  function token() {
    try {
      return sessionStorage.getItem(tokenKey);
    } catch (err) {
      return null; // private mode without storage: the participant cookie identifies us
    }
  }

  async function beat() {
    if (state.stopped) return;
    const headers = { Accept: "application/json" };
    const bearer = token();
    if (bearer) headers.Authorization = `Bearer ${bearer}`;
    state.sent += 1;
    try {
      const response = await fetch(`${base}/participant/heartbeat`, {
        method: "POST",
        headers,
        credentials: "same-origin",
        cache: "no-store",
        keepalive: true, // the beat sent as the page is hidden still arrives
      });
      state.lastStatus = response.status;
      if (STOP_STATUS.has(response.status)) stop();
    } catch (err) {
      state.lastStatus = 0; // network error: the next beat tries again
    }
  }

  function start() {
    if (timer === null && !state.stopped) timer = window.setInterval(beat, periodMs);
  }

  function stop() {
    state.stopped = true;
    if (timer !== null) window.clearInterval(timer);
    timer = null;
  }

  document.addEventListener("visibilitychange", () => {
    beat();
    if (document.visibilityState === "visible") start();
    else if (timer !== null) {
      window.clearInterval(timer);
      timer = null;
    }
  });

  if (document.visibilityState === "visible") start();
  window.RDYN = Object.assign(window.RDYN || {}, { heartbeat: state });
})();
