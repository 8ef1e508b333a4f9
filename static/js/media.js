// Player for media clips (format "rdyn-media/1", app/worlds/base.py): a video or an image
// sequence, with the API of RDYN.ClipPlayer (clip.js): constructor(container, clip, {speed,
// title}), play(startTime) → Promise<bool ended>, stop(), seek(step), destroy(), `watched`,
// `plays`, and the clipstart / clipended / clipstopped events on the container.
//
// One clock drives the player, as in clip.js: the clip lasts steps · dt seconds of clip time,
// played at `speed`; players given one startTime (playInSync) run on one clock. A <video> (muted,
// playsinline, no controls) plays at playbackRate = speed and is pulled back onto the clock
// when it drifts more than MAX_DRIFT; an image sequence is drawn frame by frame on a <canvas>
// (frame i shown from i / fps to (i + 1) / fps). While the frame due is not loaded yet (a video
// still buffering, an image still downloading) the clock of this player waits, so every part of
// the clip is seen before it counts as watched. A clip with "segments" (a rating continuation
// of several videos, app/worlds/db_rating.py) plays its segments one after another.
// No dependencies; exposes window.RDYN.MediaPlayer (and RDYN.playInSync if clip.js is absent).

(function () {
  "use strict";

  const MAX_DRIFT = 0.15; // seconds of clip time a video may stray from the clock
  // The playback rates Chromium accepts (it throws outside them); faster clip speeds play at
  // MAX_RATE, and the drift correction (MAX_DRIFT) keeps the video on the clock.
  const MIN_RATE = 0.0625;
  const MAX_RATE = 16;
  const END_EPSILON = 0.001; // seek this far before a video's end to show its last frame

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

  // The parts of a clip: its segments, or the clip itself; each with its start and duration.
  function partsOf(clip) {
    const list = Array.isArray(clip.segments) && clip.segments.length ? clip.segments : [clip];
    let start = 0;
    return list.map((p) => {
      const dt = Number(p.dt) || 1 / (Number(p.fps) || 10);
      const duration = (Number(p.steps) || 0) * dt;
      const part = { clip: p, kind: p.kind, start, duration, fps: Number(p.fps) || 1 / dt };
      start += duration;
      return part;
    });
  }

  class MediaPlayer {
    // container: an element the player fills; clip: clip JSON; options: {speed, title}.
    constructor(container, clip, options = {}) {
      this.container = container;
      this.clip = clip;
      this.speed = Number(options.speed) > 0 ? Number(options.speed) : 1;
      this.title = options.title || "Clip";
      this.dt = Number(clip.dt) || 0.1;
      this.parts = partsOf(clip);
      const last = this.parts[this.parts.length - 1];
      this.duration = last.start + last.duration; // seconds of clip time
      this.lastStep = this.duration / this.dt;
      this.playing = false;
      this.plays = 0; // started plays
      this.endedCount = 0; // plays watched to the end
      this._frame = null;
      this._resolve = null;
      this._current = null;
      this._build();
      this.seek(0);
    }

    _build() {
      const root = htmlEl("div", "clip-player media-player", this.container);
      this.root = root;
      const box = htmlEl("div", "media-view", root);
      box.setAttribute("role", "img");
      box.setAttribute("aria-label", this.title);
      const w = Number(this.clip.width) || 16;
      const h = Number(this.clip.height) || 9;
      // CSSOM styles (allowed by the CSP's style-src 'self', unlike style attributes in markup)
      Object.assign(box.style, { position: "relative", width: "100%", aspectRatio: `${w} / ${h}` });
      Object.assign(box.style, { maxHeight: "46vh", background: "#000", borderRadius: "6px" });
      box.style.overflow = "hidden";
      for (const part of this.parts) {
        part.el = part.kind === "video" ? this._video(part, box) : this._canvas(part, box);
        Object.assign(part.el.style, { position: "absolute", inset: "0", width: "100%" });
        Object.assign(part.el.style, { height: "100%", objectFit: "contain", display: "none" });
      }
      const bar = htmlEl("div", "clip-time", root);
      this.progress = htmlEl("div", "clip-progress", bar);
      this.progress.setAttribute("role", "progressbar");
      this.progress.setAttribute("aria-label", `${this.title} time`);
      this.progress.setAttribute("aria-valuemin", "0");
      this.progress.setAttribute("aria-valuemax", fmt(this.duration));
      this.progressFill = htmlEl("div", "clip-progress-fill", this.progress);
      this.timeText = htmlEl("span", "clip-seconds", bar);
    }

    _video(part, box) {
      const video = htmlEl("video", "media-video", box);
      video.muted = true;
      video.defaultMuted = true;
      video.playsInline = true;
      video.setAttribute("playsinline", "");
      video.setAttribute("muted", "");
      video.preload = "auto";
      video.controls = false;
      video.disablePictureInPicture = true;
      video.src = part.clip.src;
      video.load();
      return video;
    }

    _canvas(part, box) {
      const canvas = htmlEl("canvas", "media-frames", box);
      canvas.width = Number(part.clip.width) || Number(this.clip.width) || 320;
      canvas.height = Number(part.clip.height) || Number(this.clip.height) || 180;
      part.images = (part.clip.frames || []).map((url) => {
        const img = new Image();
        img.decoding = "async";
        // a paused player shows its frame as soon as it arrives (the first one, on a new page)
        img.addEventListener("load", () => {
          if (!this.playing && this._current === part) this.seek(this.step || 0);
        });
        img.src = url;
        return img;
      });
      part.shown = -1;
      return canvas;
    }

    // The part playing at clip time t and the time within it.
    _at(t) {
      let part = this.parts[0];
      for (const p of this.parts) if (t >= p.start) part = p;
      return [part, Math.min(part.duration, Math.max(0, t - part.start))];
    }

    _show(part) {
      if (this._current === part) return;
      if (this._current) {
        this._current.el.style.display = "none";
        if (this._current.kind === "video") this._current.el.pause();
      }
      part.el.style.display = "block";
      this._current = part;
    }

    // Whether the frame due at time `local` of `part` can be shown now.
    _ready(part, local) {
      // HAVE_CURRENT_DATA (2), not FUTURE_DATA: at its end a video has no future data
      if (part.kind === "video") return (part.el.readyState >= 2 && !part.el.seeking) || part.el.ended;
      const i = Math.min(part.images.length - 1, Math.floor(local * part.fps + 1e-9));
      const img = part.images[i];
      return !img || (img.complete && img.naturalWidth > 0);
    }

    _draw(part, local, playing) {
      if (part.kind === "video") {
        const video = part.el;
        const end = Math.max(0, (video.duration || part.duration) - END_EPSILON);
        const target = Math.min(local, end);
        if (playing && local < part.duration) {
          video.playbackRate = Math.min(MAX_RATE, Math.max(MIN_RATE, this.speed));
          if (Math.abs(video.currentTime - target) > MAX_DRIFT) video.currentTime = target;
          if (video.paused) video.play().catch(() => {});
        } else {
          if (!video.paused) video.pause();
          if (Math.abs(video.currentTime - target) > 1e-3) video.currentTime = target;
        }
        return;
      }
      const i = Math.min(part.images.length - 1, Math.floor(local * part.fps + 1e-9));
      const img = part.images[i];
      if (i === part.shown || !img || !img.complete || !img.naturalWidth) return;
      const ctx = part.el.getContext("2d");
      ctx.clearRect(0, 0, part.el.width, part.el.height);
      ctx.drawImage(img, 0, 0, part.el.width, part.el.height);
      part.shown = i;
    }

    _time(t) {
      const frac = this.duration > 0 ? t / this.duration : 1;
      this.progressFill.style.width = `${(frac * 100).toFixed(1)}%`;
      this.progress.setAttribute("aria-valuenow", fmt(t));
      this.timeText.textContent = `${fmt(t)} s / ${fmt(this.duration)} s`;
    }

    // Show the clip at fractional step s (steps of clip.dt), paused.
    seek(s) {
      const t = Math.min(this.duration, Math.max(0, s * this.dt));
      const [part, local] = this._at(t);
      this._show(part);
      this._draw(part, local, false);
      this._time(t);
      this.step = s;
    }

    // Play from the start; resolves true when the clip reached its end, false if stopped.
    // startTime (a performance.now() value) lets several players share one clock.
    play(startTime) {
      this.stop();
      this.plays += 1;
      this.playing = true;
      this.container.dispatchEvent(new CustomEvent("clipstart", { bubbles: true }));
      this.root.classList.add("is-playing");
      this.root.classList.remove("has-ended");
      let start = startTime === undefined ? performance.now() : startTime;
      const wallDuration = (this.duration * 1000) / this.speed;
      let previous = null;
      return new Promise((resolve) => {
        this._resolve = resolve;
        const tick = (now) => {
          let t = (Math.max(0, now - start) / 1000) * this.speed;
          const [part, local] = this._at(Math.min(t, this.duration));
          if (previous !== null && t < this.duration && !this._ready(part, local)) {
            start += now - previous; // this player's clock waits for the frame due
            t = (Math.max(0, now - start) / 1000) * this.speed;
          }
          previous = now;
          if (now - start >= wallDuration) {
            this.seek(this.lastStep);
            this._finish(true);
            return;
          }
          const [p, l] = this._at(t);
          this._show(p);
          this._draw(p, l, true);
          this._time(t);
          this.step = t / this.dt;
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
      for (const p of this.parts) if (p.kind === "video" && !p.el.paused) p.el.pause();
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
      for (const p of this.parts) {
        if (p.kind === "video") {
          p.el.removeAttribute("src");
          p.el.load(); // releases the decoder
        }
      }
      this.root.remove();
    }
  }

  // Start several players on one clock; resolves when all have ended (array of booleans).
  function playInSync(players) {
    const start = performance.now();
    return Promise.all(players.map((p) => p.play(start)));
  }

  const RDYN = (window.RDYN = window.RDYN || {});
  RDYN.MediaPlayer = MediaPlayer;
  if (!RDYN.playInSync) RDYN.playInSync = playInSync;
})();
