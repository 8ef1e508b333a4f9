// Participant page: replay the clips the participant was shown, with the participants' player
// (clip.js), as they saw them: a sub-query's context alone, its two continuations side by side
// (A on the left, B on the right) playing together. The viewer is a panel fixed in the
// window, so it opens in view wherever the page is scrolled. Clips are fetched from
// body[data-clip-base]/{query}/{node}.json.
(function () {
  "use strict";

  let players = [];

  function stopAll() {
    for (const player of players) player.destroy();
    players = [];
  }

  async function fetchClip(button) {
    const base = document.body.dataset.clipBase;
    const url = `${base}/${button.dataset.clipQuery}/${button.dataset.clipNode}.json`;
    const response = await fetch(url, { credentials: "same-origin" });
    if (!response.ok) throw new Error(`HTTP ${response.status}`);
    return response.json();
  }

  // The buttons to play for a click: the context alone, or both continuations of the row
  // (in the row's order, A then B as on screen) when either one is clicked.
  function shownWith(button) {
    const row = button.closest("tr");
    const all = row ? [...row.querySelectorAll("button[data-clip-node]")] : [button];
    const [context, ...continuations] = all;
    if (button === context || continuations.length === 0) return [button];
    return continuations;
  }

  async function show(button) {
    const speed = Number(document.body.dataset.clipSpeed) || 1;
    const viewer = document.getElementById("clip-viewer");
    const stage = document.getElementById("clip-viewer-stage");
    const title = document.getElementById("clip-viewer-title");
    const buttons = shownWith(button);
    const label = buttons.length > 1 ? buttons[0].dataset.clipLabel.replace(/ · .*$/, " · A and B as on screen") : button.dataset.clipLabel;
    title.textContent = `${label} (loading…)`;
    viewer.hidden = false;
    viewer.classList.toggle("is-pair", buttons.length > 1);
    try {
      const clips = await Promise.all(buttons.map(fetchClip));
      stopAll();
      stage.replaceChildren();
      stage.classList.toggle("clip-viewer-pair", clips.length > 1);
      clips.forEach((clip, i) => {
        const card = document.createElement("div");
        card.className = "clip-viewer-card";
        card.dataset.clipId = clip.id;
        if (clips.length > 1) {
          const side = document.createElement("p");
          side.className = "clip-viewer-side";
          side.textContent = buttons[i].dataset.clipLabel.replace(/^.* · /, "");
          card.appendChild(side);
        }
        stage.appendChild(card);
        const options = { speed, title: buttons[i].dataset.clipLabel };
        players.push(window.RDYN.makePlayer(card, clip, options)); // by clip.format (players.js)
      });
      stage.dataset.clipId = clips.map((c) => c.id).join(" ");
      title.textContent = `${label} · clip ${clips.map((c) => c.id).join(", ")}`;
      window.RDYN.playInSync(players);
    } catch (error) {
      title.textContent = `${label}: could not load the clip (${error.message})`;
    }
  }

  document.addEventListener("DOMContentLoaded", () => {
    document.addEventListener("click", (event) => {
      const button = event.target.closest("button[data-clip-node]");
      if (button) show(button);
    });
    const replay = document.getElementById("clip-replay");
    if (replay) replay.addEventListener("click", () => players.length && window.RDYN.playInSync(players));
    const close = document.getElementById("clip-close");
    if (close) {
      close.addEventListener("click", () => {
        stopAll();
        document.getElementById("clip-viewer").hidden = true;
      });
    }
  });
})();
