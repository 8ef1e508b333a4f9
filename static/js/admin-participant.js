// Participant page: replay any clip the participant was shown, with the participants' player
// (clip.js). Clips are fetched from body[data-clip-base]/{query}/{node}.json.
(function () {
  "use strict";

  let player = null;

  async function show(button) {
    const base = document.body.dataset.clipBase;
    const speed = Number(document.body.dataset.clipSpeed) || 1;
    const viewer = document.getElementById("clip-viewer");
    const stage = document.getElementById("clip-viewer-stage");
    const title = document.getElementById("clip-viewer-title");
    const url = `${base}/${button.dataset.clipQuery}/${button.dataset.clipNode}.json`;
    title.textContent = `${button.dataset.clipLabel} (loading…)`;
    viewer.hidden = false;
    try {
      const response = await fetch(url, { credentials: "same-origin" });
      if (!response.ok) throw new Error(`HTTP ${response.status}`);
      const clip = await response.json();
      if (player) player.destroy();
      player = new window.RDYN.ClipPlayer(stage, clip, { speed, title: button.dataset.clipLabel });
      title.textContent = `${button.dataset.clipLabel} · clip ${clip.id}`;
      stage.dataset.clipId = clip.id;
      player.play();
    } catch (error) {
      title.textContent = `${button.dataset.clipLabel}: could not load the clip (${error.message})`;
    }
  }

  document.addEventListener("DOMContentLoaded", () => {
    document.addEventListener("click", (event) => {
      const button = event.target.closest("button[data-clip-node]");
      if (button) show(button);
    });
    const replay = document.getElementById("clip-replay");
    if (replay) replay.addEventListener("click", () => player && player.play());
    const close = document.getElementById("clip-close");
    if (close) {
      close.addEventListener("click", () => {
        if (player) player.destroy();
        player = null;
        document.getElementById("clip-viewer").hidden = true;
      });
    }
  });
})();
