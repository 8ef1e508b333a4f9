// JSON client for the participant API (docs/participant-api.md).
//
// Every request is retried on network errors and on 502/503/504 with exponential backoff
// (0.5, 1, 2, 4 … s, capped at 30 s), for as long as the page is open, while a
// "Reconnecting…" banner shows, so an answer the participant gave is never lost; when the
// browser says it is back online (the `online` event) the waiting retry goes at once. The answer
// endpoints are idempotent on the server, so a retry after a lost response is applied once.
// Exposes window.RDYN.Api and window.RDYN.ApiError.

(function () {
  "use strict";

  const RETRY_STATUS = new Set([502, 503, 504]);
  const FIRST_DELAY_MS = 500;
  const MAX_DELAY_MS = 30000;

  class ApiError extends Error {
    constructor(status, message) {
      super(message);
      this.status = status;
    }
  }

  // Wait ms, or less if the browser comes back online meanwhile (then retrying is worth it now).
  function waitToRetry(ms) {
    return new Promise((resolve) => {
      const done = () => {
        clearTimeout(timer);
        window.removeEventListener("online", done);
        resolve();
      };
      const timer = setTimeout(done, ms);
      window.addEventListener("online", done);
    });
  }

  // FastAPI puts a string in `detail`, or a list of {loc, msg} for a malformed body.
  function detailText(payload, status) {
    const detail = payload && payload.detail;
    if (typeof detail === "string" && detail) return detail;
    if (Array.isArray(detail) && detail.length) {
      return detail
        .map((d) => (d && d.msg ? `${(d.loc || []).slice(1).join(".")} ${d.msg}`.trim() : String(d)))
        .join("; ");
    }
    return `The server answered ${status}.`;
  }

  class Api {
    // base: "/api/v1"; banner: {reconnecting(on, attempt)} callbacks for the UI.
    constructor(base, banner) {
      this.base = base.replace(/\/+$/, "");
      this.banner = banner;
      this.token = null;
    }

    // Send one request, retrying until the server answers with something other than a
    // gateway/unavailable status. Returns {status, data}.
    async send(method, path, body) {
      let delay = FIRST_DELAY_MS;
      for (let attempt = 1; ; attempt++) {
        const headers = { Accept: "application/json" };
        if (body !== undefined) headers["Content-Type"] = "application/json";
        if (this.token) headers.Authorization = `Bearer ${this.token}`;
        let response = null;
        try {
          response = await fetch(this.base + path, {
            method,
            headers,
            body: body === undefined ? undefined : JSON.stringify(body),
            credentials: "same-origin",
            cache: "no-store",
          });
        } catch (err) {
          response = null; // network error: retry
        }
        if (response && !RETRY_STATUS.has(response.status)) {
          let data = null;
          try {
            data = await response.json();
          } catch (err) {
            data = null;
          }
          if (attempt > 1) this.banner.reconnecting(false, attempt);
          return { status: response.status, data };
        }
        this.banner.reconnecting(true, attempt);
        await waitToRetry(delay);
        delay = Math.min(delay * 2, MAX_DELAY_MS);
      }
    }

    // Like send, but a non-2xx answer becomes an ApiError carrying the server's message.
    async json(method, path, body) {
      const { status, data } = await this.send(method, path, body);
      if (status >= 200 && status < 300) return data;
      throw new ApiError(status, detailText(data, status));
    }
  }

  window.RDYN = Object.assign(window.RDYN || {}, { Api, ApiError });
})();
