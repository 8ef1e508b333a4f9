// Player for media clips (format "rdyn-media/1", app/worlds/base.py): a video or an image
// sequence, with the API of RDYN.ClipPlayer (clip.js): constructor(container, clip, {speed,
// title}), play(startTime) → Promise<bool ended>, stop(), seek(step), destroy(), `watched`,
// `plays`, and the clipstart / clipended / clipstopped events on the container.
//
// One clock drives the player, as every player (playback.js): the clip lasts steps · dt seconds of clip time,
// played at `speed`; players given one startTime (playInSync) run on one clock. A <video> (muted,
// playsinline, no controls) plays at playbackRate = speed and is pulled back onto the clock
// when it drifts more than MAX_DRIFT; an image sequence is drawn frame by frame on a <canvas>
// (frame i shown from i / fps to (i + 1) / fps). While the frame due is not loaded yet (a video
// still buffering, an image still downloading) the clock of this player waits, so every part of
// the clip is seen before it counts as watched. A clip with "segments" (a rating continuation
// of several videos, app/worlds/db_rating.py) plays its segments one after another.
// It extends RDYN.Playback (playback.js, load it first), which plays, stops and reports; its own
// hooks draw the part due, make the clock wait and pause the videos. Exposes window.RDYN.MediaPlayer.

(function () {
  "use strict";

  const MAX_DRIFT = 0.15; // seconds of clip time a video may stray from the clock
  // The playback rates Chromium accepts (it throws outside them); faster clip speeds play at
  // MAX_RATE, and the drift correction (MAX_DRIFT) keeps the video on the clock.
  const MIN_RATE = 0.0625;
  const MAX_RATE = 16;
  const END_EPSILON = 0.001; // seek this far before a video's end to show its last frame
  if (!window.RDYN || !window.RDYN.Playback) throw new Error("media.js: load playback.js first");
  const { Playback } = window.RDYN;
  const { htmlEl } = Playback;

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

  class MediaPlayer extends Playback {
    // container: an element the player fills; clip: clip JSON; options: {speed, title}.
    constructor(container, clip, options = {}) {
      super(container, clip, options, "Clip");
      this.parts = partsOf(clip);
      const last = this.parts[this.parts.length - 1];
      this.duration = last.start + last.duration; // seconds of clip time
      this.lastStep = this.duration / this.dt;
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
      this._buildTime(root);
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

    // Show the clip at fractional step s (steps of clip.dt), paused.
    seek(s) {
      const t = this._timeAt(s);
      const [part, local] = this._at(t);
      this._show(part);
      this._draw(part, local, false);
      this._showTime(t);
      this.step = s;
    }

    // While playing: the part due at clip time t, at its time, on the clock.
    _drawPlaying(t) {
      const [part, local] = this._at(t);
      this._show(part);
      this._draw(part, local, true);
      this._showTime(t);
      this.step = t / this.dt;
    }

    // The clock waits while the frame due at t (before the end) is not loaded yet.
    _waiting(t) {
      const [part, local] = this._at(t);
      return !this._ready(part, local);
    }

    _halt() {
      for (const p of this.parts) if (p.kind === "video" && !p.el.paused) p.el.pause();
    }

    _release() {
      for (const p of this.parts) {
        if (p.kind === "video") {
          p.el.removeAttribute("src");
          p.el.load(); // releases the decoder
        }
      }
    }
  }

  window.RDYN.MediaPlayer = MediaPlayer;
})();
