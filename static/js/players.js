// The one way the participant page makes a clip player: RDYN.makePlayer(container, clip,
// options) picks the player by clip.format (app/worlds/base.py):
//   "rdyn-clip/1" (or no format)  RDYN.ClipPlayer     clip.js      driving
//   "rdyn-topdown/1"              RDYN.TopDownPlayer  topdown.js   any 2D top-down scene
//   "rdyn-media/1"                RDYN.MediaPlayer    media.js     a video or image sequence
// Every player has the same API (play(startTime) -> Promise<bool ended>, stop(), seek(s),
// destroy(), watched, plays) and fires clipstart / clipended / clipstopped on its container,
// so RDYN.playInSync (playback.js) plays any of them on one clock. A clip no player can show (an
// unknown format, a player script missing, a clip its player refuses) gets a MessagePlayer: a
// clear message in the player's box, never a crash; it never ends, so nothing unlocks on it.
// Load after playback.js, clip.js, topdown.js and media.js, before views.js.

(function () {
  "use strict";

  const PLAYERS = {
    "rdyn-clip/1": { name: "ClipPlayer", script: "clip.js" },
    "rdyn-topdown/1": { name: "TopDownPlayer", script: "topdown.js" },
    "rdyn-media/1": { name: "MediaPlayer", script: "media.js" },
  };
  const DEFAULT_FORMAT = "rdyn-clip/1";

  // Stands in for a player: shows why the clip cannot be shown; same API, never ends.
  class MessagePlayer {
    constructor(container, message, options = {}) {
      this.container = container;
      this.title = options.title || "Clip";
      this.playing = false;
      this.plays = 0;
      this.endedCount = 0;
      this.message = message;
      this.root = document.createElement("div");
      this.root.className = "clip-player player-unavailable";
      const text = document.createElement("p");
      text.className = "player-message";
      text.setAttribute("role", "alert");
      text.textContent = `${this.title}: this clip cannot be shown. ${message}`;
      this.root.appendChild(text);
      container.appendChild(this.root);
    }

    play() {
      return Promise.resolve(false);
    }

    stop() {}

    seek() {}

    get watched() {
      return this.endedCount > 0;
    }

    destroy() {
      this.root.remove();
    }
  }

  function makePlayer(container, clip, options = {}) {
    const format = clip && clip.format ? String(clip.format) : DEFAULT_FORMAT;
    const entry = PLAYERS[format];
    if (!entry) {
      console.error(`makePlayer: unknown clip format ${JSON.stringify(format)}`);
      return new MessagePlayer(container, `Its format “${format}” is not one this page knows.`, options);
    }
    const Player = (window.RDYN || {})[entry.name];
    if (typeof Player !== "function") {
      console.error(`makePlayer: ${entry.name} is missing (${entry.script} not loaded)`);
      return new MessagePlayer(container, `The player for “${format}” (${entry.script}) did not load; please reload the page.`, options);
    }
    try {
      return new Player(container, clip, options);
    } catch (err) {
      console.error(`makePlayer: ${entry.name} refused the clip`, err);
      // a partly built player may have left elements behind
      container.replaceChildren();
      return new MessagePlayer(container, `Its data is not valid for “${format}”: ${err.message}`, options);
    }
  }

  window.RDYN = Object.assign(window.RDYN || {}, { makePlayer, MessagePlayer, CLIP_PLAYERS: PLAYERS });
})();
