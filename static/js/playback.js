// The playback core of every clip player (RDYN.ClipPlayer in clip.js, RDYN.TopDownPlayer in
// topdown.js, RDYN.MediaPlayer in media.js): RDYN.Playback, the base class they extend, and
// RDYN.playInSync. It owns what a play is: play(startTime) → Promise<bool ended> (plays += 1,
// `playing`, the clipstart event, the is-playing / has-ended classes on the player's root, one
// clock driven by requestAnimationFrame, resolving true at the clip's end and false if
// stopped), stop(), the clipended / clipstopped events, `watched`, `plays`, `endedCount`, the
// progress bar and time text, destroy(). A player builds its own view (this.root, calling
// _buildTime(root) for the bar), sets this.duration (seconds of clip time) and this.lastStep,
// and implements seek(s) (draw step s, paused; ending with _showTime(_timeAt(s)) and
// this.step = s). Hooks it may override, each a no-op or the plain case here:
//   _drawPlaying(t)  draw clip time t while playing (default: seek(t / dt))
//   _waiting(t)      true while the frame due at t cannot be shown: this player's clock waits
//   _halt()          a play has finished or stopped (e.g. pause a video)
//   _release()       destroy(): free what the player holds (default: its ResizeObserver)
// Load before clip.js, topdown.js and media.js. No dependencies; exposes window.RDYN.Playback
// (with the DOM helpers Playback.svgEl / htmlEl / fmt the players share) and RDYN.playInSync.

(function () {
  "use strict";

  const SVG_NS = "http://www.w3.org/2000/svg";

  function svgEl(name, attrs, parent) {
    const el = document.createElementNS(SVG_NS, name);
    for (const [key, value] of Object.entries(attrs || {})) el.setAttribute(key, String(value));
    if (parent) parent.appendChild(el);
    return el;
  }

  function htmlEl(name, className, parent, text) {
    const el = document.createElement(name);
    if (className) el.className = className;
    if (text !== undefined) el.textContent = text;
    if (parent) parent.appendChild(el);
    return el;
  }

  function fmt(t) {
    return t.toFixed(1);
  }

  class Playback {
    // container: an element the player fills; clip: clip JSON; options: {speed, title};
    // defaultTitle: the title when options give none.
    constructor(container, clip, options, defaultTitle) {
      this.container = container;
      this.clip = clip;
      this.speed = Number(options.speed) > 0 ? Number(options.speed) : 1;
      this.title = options.title || defaultTitle;
      this.dt = Number(clip.dt) || 0.1;
      this.playing = false;
      this.plays = 0; // started plays
      this.endedCount = 0; // plays watched to the end
      this._frame = null;
      this._resolve = null;
    }

    // The progress bar and the time text under the view (call once this.duration is set).
    _buildTime(root) {
      const bar = htmlEl("div", "clip-time", root);
      this.progress = htmlEl("div", "clip-progress", bar);
      this.progress.setAttribute("role", "progressbar");
      this.progress.setAttribute("aria-label", `${this.title} time`);
      this.progress.setAttribute("aria-valuemin", "0");
      this.progress.setAttribute("aria-valuemax", fmt(this.duration));
      this.progressFill = htmlEl("div", "clip-progress-fill", this.progress);
      this.timeText = htmlEl("span", "clip-seconds", bar);
    }

    // Call this._fit() whenever the element changes size (where ResizeObserver exists).
    _observeResize(el) {
      if (window.ResizeObserver) {
        this._resize = new ResizeObserver(() => this._fit());
        this._resize.observe(el);
      }
    }

    // Clip time (seconds) of fractional step s, within the clip.
    _timeAt(s) {
      return Math.min(this.duration, Math.max(0, s * this.dt));
    }

    _showTime(t) {
      const frac = this.duration > 0 ? t / this.duration : 1;
      this.progressFill.style.width = `${(frac * 100).toFixed(1)}%`;
      this.progress.setAttribute("aria-valuenow", fmt(t));
      this.timeText.textContent = `${fmt(t)} s / ${fmt(this.duration)} s`;
    }

    _drawPlaying(t) {
      this.seek(t / this.dt);
    }

    _waiting() {
      return false;
    }

    _halt() {}

    _release() {
      if (this._resize) this._resize.disconnect();
    }

    // Play from the start; resolves true when the clip reached its end, false if stopped.
    // startTime (a performance.now() value) lets several players share one clock.
    play(startTime) {
      this.stop();
      this.plays += 1;
      this.playing = true;
      // clipstart / clipstopped / clipended: the trial log counts plays and watch time
      this.container.dispatchEvent(new CustomEvent("clipstart", { bubbles: true }));
      this.root.classList.add("is-playing");
      this.root.classList.remove("has-ended");
      let start = startTime === undefined ? performance.now() : startTime;
      const wallDuration = (this.duration * 1000) / this.speed;
      let previous = null;
      return new Promise((resolve) => {
        this._resolve = resolve;
        const tick = (now) => {
          if (previous !== null) {
            const t = (Math.max(0, now - start) / 1000) * this.speed;
            if (t < this.duration && this._waiting(t)) start += now - previous; // the clock waits
          }
          previous = now;
          const elapsed = Math.max(0, now - start);
          if (elapsed >= wallDuration) {
            this.seek(this.lastStep);
            this._finish(true);
            return;
          }
          this._drawPlaying((elapsed / 1000) * this.speed);
          this._frame = requestAnimationFrame(tick);
        };
        this.seek(0);
        this._frame = requestAnimationFrame(tick);
      });
    }

    _finish(ended) {
      if (this._frame !== null) cancelAnimationFrame(this._frame);
      this._frame = null;
      this.playing = false;
      this._halt();
      this.root.classList.remove("is-playing");
      if (ended) {
        this.endedCount += 1;
        this.root.classList.add("has-ended");
        this.container.dispatchEvent(new CustomEvent("clipended", { bubbles: true }));
      } else {
        this.container.dispatchEvent(new CustomEvent("clipstopped", { bubbles: true }));
      }
      const resolve = this._resolve;
      this._resolve = null;
      if (resolve) resolve(ended);
    }

    stop() {
      if (this.playing) this._finish(false);
    }

    get watched() {
      return this.endedCount > 0;
    }

    destroy() {
      this.stop();
      this._release();
      this.root.remove();
    }
  }

  Object.assign(Playback, { svgEl, htmlEl, fmt });

  // Start several players on one clock; resolves when all have ended (array of booleans).
  function playInSync(players) {
    const start = performance.now();
    return Promise.all(players.map((p) => p.play(start)));
  }

  window.RDYN = Object.assign(window.RDYN || {}, { Playback, playInSync });
})();
