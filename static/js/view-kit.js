// What the participant views share (views.js): DOM helpers, the clip card, the per-trial
// event log, and the page's words for the study's world. Load after players.js, before
// views.js. Exposes window.RDYN.viewKit.

(function () {
  "use strict";

  const { makePlayer } = window.RDYN;

  // ---- the page's words ---------------------------------------------------------------------
  //
  // The participant state carries the study's world: {"name", "title", "renderer", "text":
  // {"agent", "task", "instructions", ...}} (app/worlds/base.py World.text). A driving study
  // (or a state without a world) gets today's driving words, unchanged; any other world gets
  // neutral words built from its text (a task that is a question becomes the page's question). Either way, optional text keys override single words:
  // question, legend_ego, legend_other, rating_heading, rating_item (the noun of a rated clip,
  // e.g. "Robot": "Robot 1", "rate 1 more robot"), rating_prompt (used only when the study
  // sends no prompt). docs/worlds-d.md lists them.
  const HINT = "First watch what happened so far, then the two ways it could go on. The choice unlocks when both have played.";
  const DRIVING_WORDS = {
    legend: true,
    legendShape: "car",
    legendEgo: "You (the car you ride in)",
    legendOther: "Other car",
    question: "Which car would you rather ride in?",
    practiceQuestion: "Practice: which car would you rather ride in?",
    hint: HINT,
    ratingHeading: "How much would you like to ride in each car?",
    ratingItem: "Car",
    ratingItems: "cars",
    ratingPrompt: "I would like to ride this car.",
    ratingHint: (prompt) =>
      `First watch what happened so far, then each way it could go on (they play in turn). Rate each car on: “${prompt}”`,
    instructions: "",
  };

  function lowerFirst(text) {
    return text ? text.charAt(0).toLowerCase() + text.slice(1) : text;
  }

  function upperFirst(text) {
    return text ? text.charAt(0).toUpperCase() + text.slice(1) : text;
  }

  function textOf(text, key) {
    const value = text && typeof text[key] === "string" ? text[key].trim() : "";
    return value || null;
  }

  // "You (the blue robot)"; "You: the robot (blue)" when the agent has its own brackets.
  function egoLegend(agent) {
    if (!agent || agent.toLowerCase() === "you") return "You";
    return agent.includes("(") ? `You: ${agent}` : `You (${agent})`;
  }

  // The words for a participant state (ctx.state); see above.
  function worldWords(state) {
    const world = (state && state.world) || null;
    const text = (world && world.text) || {};
    const driving = !world || world.name === "driving" || world.renderer === "driving";
    const words = Object.assign({}, DRIVING_WORDS);
    if (!driving) {
      const agent = textOf(text, "agent");
      // the task sentence: a question ("Which would you rather the robot do?") is the page's
      // question; a statement ("The clips show …") goes before the hint
      const task = textOf(text, "task");
      const asks = Boolean(task && task.endsWith("?"));
      Object.assign(words, {
        legend: world.renderer !== "media",
        legendShape: "round",
        legendEgo: egoLegend(agent),
        legendOther: "Others",
        question: asks ? task : "Which continuation do you prefer?",
        hint: task && !asks ? `${task} ${HINT}` : HINT,
        ratingHeading: "How much do you like each continuation?",
        ratingItem: "Clip",
        ratingPrompt: "I like this continuation.",
        instructions: textOf(text, "instructions") || "",
      });
    }
    const question = textOf(text, "question");
    if (question) words.question = question;
    if (question || !driving) words.practiceQuestion = `Practice: ${lowerFirst(words.question)}`;
    const ego = textOf(text, "legend_ego");
    const other = textOf(text, "legend_other");
    if (ego) words.legendEgo = ego;
    if (other) words.legendOther = other;
    if (ego || other) words.legend = true;
    const heading = textOf(text, "rating_heading");
    if (heading) words.ratingHeading = heading;
    const prompt = textOf(text, "rating_prompt");
    if (prompt) words.ratingPrompt = prompt;
    const item = textOf(text, "rating_item");
    if (item) words.ratingItem = upperFirst(item);
    if (item || !driving) {
      const noun = lowerFirst(words.ratingItem);
      words.ratingItems = `${noun}s`;
      words.ratingHint = (p) =>
        `First watch what happened so far, then each way it could go on (they play in turn). Rate each ${noun} on: “${p}”`;
    }
    return words;
  }

  // ---- DOM helpers ----------------------------------------------------------------------------

  function el(tag, attrs, children) {
    const node = document.createElement(tag);
    for (const [key, value] of Object.entries(attrs || {})) {
      if (value === null || value === undefined || value === false) continue;
      if (key === "text") node.textContent = value;
      else if (key === "class") node.className = value;
      else node.setAttribute(key, value === true ? "" : String(value));
    }
    for (const child of children || []) if (child) node.appendChild(child);
    return node;
  }

  function button(text, cls, attrs) {
    return el("button", Object.assign({ type: "button", class: `button ${cls || ""}`, text }, attrs));
  }

  // Plain text from the server as paragraphs; lines starting with "- " become a list.
  function richText(text) {
    const box = el("div", { class: "prose" });
    for (const block of String(text || "").split(/\n\s*\n/)) {
      const lines = block.split("\n").map((l) => l.trim()).filter(Boolean);
      if (!lines.length) continue;
      if (lines.every((l) => l.startsWith("- "))) {
        box.appendChild(el("ul", {}, lines.map((l) => el("li", { text: l.slice(2) }))));
      } else {
        box.appendChild(el("p", { text: lines.join(" ") }));
      }
    }
    return box;
  }

  // The legend of who is who; none for worlds whose clips are media (their pictures say it).
  function legend(words) {
    const w = words || DRIVING_WORDS;
    if (!w.legend) return null;
    const round = w.legendShape === "round" ? " swatch-round" : "";
    return el("div", { class: "legend", "aria-label": "Legend" }, [
      el("span", { class: "legend-item" }, [
        el("span", { class: `swatch swatch-ego${round}`, "aria-hidden": "true" }),
        el("span", { text: w.legendEgo }),
      ]),
      el("span", { class: "legend-item" }, [
        el("span", { class: `swatch swatch-env${round}`, "aria-hidden": "true" }),
        el("span", { text: w.legendOther }),
      ]),
    ]);
  }

  function clipId(clip) {
    if (clip.id !== undefined) return String(clip.id);
    if (clip.query !== undefined && clip.node !== undefined) return `${clip.query}:${clip.node}`;
    return "";
  }

  // Width / height of a clip's picture when its format says (top-down bounds, media size);
  // null for driving clips (portrait, drawn by clip.js).
  function clipAspect(clip) {
    const b = clip && clip.format === "rdyn-topdown/1" ? clip.bounds : null;
    if (Array.isArray(b) && b.length === 4 && b[2] > b[0] && b[3] > b[1]) return (b[2] - b[0]) / (b[3] - b[1]);
    if (clip && clip.format === "rdyn-media/1" && clip.width > 0 && clip.height > 0) return clip.width / clip.height;
    return null;
  }

  // Clips wider than this get the wide layout (is-wide-clip): the context above the options.
  const WIDE_ASPECT = 1.3;

  // A card with a heading, a clip player and room for controls.
  function clipCard(clip, title, speed, cls) {
    const heading = el("h2", { class: "card-title", text: title });
    const stage = el("div", { class: "clip-stage" });
    const wide = (clipAspect(clip) || 0) > WIDE_ASPECT ? " is-wide-clip" : "";
    const card = el("figure", { class: `clip-card ${cls || ""}${wide}`, "data-clip-id": clipId(clip) }, [
      heading,
      stage,
    ]);
    const player = makePlayer(stage, clip, { speed, title });
    return { card, player, stage };
  }

  function statusLine() {
    return el("p", { class: "status", role: "status", "aria-live": "polite" });
  }

  function simpleView(app, children) {
    app.appendChild(el("section", { class: "panel" }, children));
    return { destroy() {} };
  }

  // ---- the per-trial event log ------------------------------------------------------------
  //
  // Every trial (sub-query, check, comprehension page, rating item) logs, with t_ms since it
  // was shown: "shown" (with the clip speed), focus / blur, page visibility ("hidden" /
  // "visible"), each clip's "play" / "replay" / "ended" / "stopped", and the view's own steps
  // ("unlock", "choose", ...). finish() adds one "watched" entry per clip: the milliseconds it
  // was playing while the page was visible, and its plays. Sent as the answer's `events`.
  const MAX_EVENTS = 1500;

  function trialLog(ctx) {
    const t0 = performance.now();
    const events = [];
    const clips = new Map();
    const now = () => Math.round(performance.now() - t0);
    const log = (type, extra) => {
      if (events.length < MAX_EVENTS) events.push(Object.assign({ type, t_ms: now() }, extra));
    };
    const settle = (c) => {
      if (c.since !== null) c.ms += performance.now() - c.since;
      c.since = null;
    };
    const onVisibility = () => {
      log(document.hidden ? "hidden" : "visible");
      for (const c of clips.values()) {
        if (document.hidden) settle(c);
        else if (c.playing) c.since = performance.now();
      }
    };
    const onFocus = () => log("focus");
    const onBlur = () => log("blur");
    document.addEventListener("visibilitychange", onVisibility);
    window.addEventListener("focus", onFocus);
    window.addEventListener("blur", onBlur);
    log("shown", { speed: (ctx && ctx.clipSpeed) || 1, visible: !document.hidden });
    if (ctx && ctx.reloaded) log("reload"); // the page was reloaded: its clips started again

    function watch(player, name) {
      const c = { ms: 0, since: null, playing: false, plays: 0 };
      clips.set(name, c);
      const box = player.container;
      box.addEventListener("clipstart", () => {
        c.plays += 1;
        c.playing = true;
        c.since = document.hidden ? null : performance.now();
        log(c.plays > 1 ? "replay" : "play", { clip: name });
      });
      const end = (type) => () => {
        settle(c);
        c.playing = false;
        log(type, { clip: name });
      };
      box.addEventListener("clipended", end("ended"));
      box.addEventListener("clipstopped", end("stopped"));
    }

    // The events to send: the log so far and the watch time of every clip (not consumed, so a
    // retried answer sends them again).
    function finish() {
      const watched = [];
      for (const [name, c] of clips) {
        settle(c);
        if (c.playing && !document.hidden) c.since = performance.now();
        watched.push({ type: "watched", clip: name, ms: Math.round(c.ms), plays: c.plays });
      }
      return events.concat(watched);
    }

    function destroy() {
      document.removeEventListener("visibilitychange", onVisibility);
      window.removeEventListener("focus", onFocus);
      window.removeEventListener("blur", onBlur);
    }
    return { log, watch, finish, destroy };
  }

  window.RDYN.viewKit = { el, button, richText, legend, clipId, clipCard, statusLine, simpleView, trialLog, worldWords, DRIVING_WORDS };
})();
