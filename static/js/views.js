// One view per step kind of GET /participant/state (docs/participant-api.md).
//
// A view is make(app, step, ctx) -> {destroy(), enable?()}; ctx.act(method, path, body) posts
// an action and renders the state it returns; ctx.clipSpeed scales clip playback.
// On screen the left option is always labelled "A" and the right one "B"; what is posted is
// the tree option ("A" = node 2n+1) drawn on that side, given by step.left.
// The shared helpers and the world's words are in view-kit.js. Exposes window.RDYN.views.

(function () {
  "use strict";

  const { playInSync } = window.RDYN;
  const { el, button, richText, legend, clipCard, statusLine, simpleView, trialLog, worldWords, DRIVING_WORDS } = window.RDYN.viewKit;

  // ---- consent, instructions, done, declined -------------------------------------------------

  function consent(app, step, ctx) {
    const agree = button("I agree", "button-primary", { "data-action": "agree" });
    const decline = button("I do not agree", "button-secondary", { "data-action": "decline" });
    const send = (value) => {
      agree.disabled = decline.disabled = true;
      ctx.act("POST", "/participant/consent", { agree: value });
    };
    agree.addEventListener("click", () => send(true));
    decline.addEventListener("click", () => send(false));
    const view = simpleView(app, [
      el("h1", { text: step.title || "Consent" }),
      richText(step.text),
      el("div", { class: "actions" }, [agree, decline]),
    ]);
    view.enable = () => {
      agree.disabled = decline.disabled = false;
    };
    return view;
  }

  // The instructions with the example clip. With a comprehension check (step.comprehension)
  // the button leads to its questions instead of the practice; after a wrong answer the
  // instructions come back with the hints of the questions answered wrongly.
  function instructions(app, step, ctx) {
    const comp = step.comprehension || null;
    const label = comp ? "Continue to the questions" : "Start the practice question";
    const next = button(label, "button-primary", {
      "data-action": "continue",
      disabled: Boolean(step.example),
    });
    const children = [el("h1", { text: "Instructions" })];
    if (comp && comp.hints && comp.hints.length) {
      children.push(
        el("div", { class: "banner banner-warning comprehension-hints", role: "alert" }, [
          el("span", { text: `Not quite. Please read the instructions again. ${comp.hints.join(" ")}` }),
        ]),
      );
    }
    const words = worldWords(ctx.state);
    children.push(richText(step.text || words.instructions));
    const key = legend(words);
    if (key) children.push(key);
    let player = null;
    let questions = null;
    if (step.example) {
      const { card, player: p } = clipCard(step.example, "Example clip", ctx.clipSpeed, "example-card");
      player = p;
      const replay = button("Replay", "button-secondary button-small", { "data-action": "replay" });
      replay.disabled = true;
      const status = statusLine();
      card.appendChild(el("div", { class: "card-controls" }, [replay]));
      children.push(card, status);
      const play = async () => {
        replay.disabled = true;
        status.textContent = "Watch the example clip…";
        await player.play();
        replay.disabled = false;
        next.disabled = false;
        status.textContent = "";
      };
      replay.addEventListener("click", play);
      play();
    }
    const section = el("section", { class: "panel panel-wide", "data-step-kind": "instructions" });
    next.addEventListener("click", () => {
      next.disabled = true;
      if (!comp) {
        ctx.act("POST", "/participant/advance", {});
        return;
      }
      if (player) player.stop();
      questions = comprehension(section, comp, ctx);
    });
    children.push(el("div", { class: "actions" }, [next]));
    for (const child of children) section.appendChild(child);
    app.appendChild(section);
    return {
      destroy() {
        if (player) player.stop();
        if (questions) questions.destroy();
      },
      enable() {
        if (questions) questions.enable();
        else next.disabled = false;
      },
    };
  }

  // The comprehension questions (one attempt): radio options in the server's (shuffled) order;
  // the answers go to POST /participant/comprehension.
  function comprehension(section, comp, ctx) {
    const trial = trialLog(ctx);
    const shownAt = performance.now();
    const submit = button("Check my answers", "button-primary", { "data-action": "submit-comprehension", disabled: true });
    const status = statusLine();
    let sent = false;
    const sets = comp.questions.map((q, i) => {
      const choices = q.options.map((o) => {
        const id = `comp-${i}-${o.id}`;
        const input = el("input", { type: "radio", name: `comp-${q.id}`, value: o.id, id });
        input.addEventListener("change", () => {
          trial.log("answer", { question: q.id, option: o.id });
          update();
        });
        const choiceLabel = el("label", { class: "comprehension-choice", for: id }, [input, el("span", { text: ` ${o.text}` })]);
        // one option per line (CSSOM styles: the page's CSP allows no style attributes)
        Object.assign(choiceLabel.style, { display: "block", margin: "0.45rem 0", cursor: "pointer" });
        return choiceLabel;
      });
      const set = el("fieldset", { class: "comprehension-question", "data-question": q.id }, [
        el("legend", { text: `${i + 1}. ${q.text}` }),
        ...choices,
      ]);
      Object.assign(set.style, { border: "1px solid #d4d8e0", borderRadius: "8px", margin: "0 0 1rem", padding: "0.5rem 1rem" });
      return set;
    });
    const answers = () => {
      const out = {};
      for (const q of comp.questions) {
        const checked = section.querySelector(`input[name="comp-${q.id}"]:checked`);
        if (checked) out[q.id] = checked.value;
      }
      return out;
    };
    function update() {
      const missing = comp.questions.length - Object.keys(answers()).length;
      submit.disabled = sent || missing > 0;
      status.textContent = missing ? `Answer ${missing} more question${missing > 1 ? "s" : ""}.` : "";
    }
    submit.addEventListener("click", () => {
      if (sent) return;
      sent = true;
      submit.disabled = true;
      trial.log("submit");
      ctx.act("POST", "/participant/comprehension", {
        attempt: comp.attempt,
        answers: answers(),
        rt_ms: Math.round(performance.now() - shownAt),
        events: trial.finish(),
      });
    });
    const left = comp.attempts - comp.attempt;
    section.replaceChildren(
      el("h1", { text: "A few questions about the task" }),
      el("p", {
        class: "hint",
        text: `Please answer these questions about the instructions (${left} attempt${left > 1 ? "s" : ""} left).`,
      }),
      ...sets,
      el("div", { class: "actions" }, [submit, status]),
    );
    section.dataset.stepKind = "comprehension";
    section.dataset.attempt = String(comp.attempt);
    window.scrollTo(0, 0);
    update();
    return {
      destroy: trial.destroy,
      enable() {
        sent = false;
        update();
      },
    };
  }

  function safeRedirect(url) {
    try {
      const parsed = new URL(url, window.location.href);
      return parsed.protocol === "https:" || parsed.protocol === "http:" ? parsed.href : null;
    } catch (err) {
      return null;
    }
  }

  function done(app, step) {
    const children = [el("h1", { text: "Thank you!" }), el("p", { text: "You have finished the study." })];
    if (step.completion_code) {
      const code = el("code", { class: "completion-code", text: step.completion_code });
      const copy = button("Copy code", "button-secondary button-small", { "data-action": "copy" });
      copy.addEventListener("click", async () => {
        try {
          await navigator.clipboard.writeText(step.completion_code);
          copy.textContent = "Copied";
        } catch (err) {
          copy.textContent = "Select the code to copy it";
        }
      });
      children.push(el("p", { text: "Your completion code:" }), el("div", { class: "code-row" }, [code, copy]));
    }
    if (step.instruction) children.push(el("p", { class: "next-step", text: step.instruction }));
    let timer = null;
    const target = step.redirect_url ? safeRedirect(step.redirect_url) : null;
    if (target) {
      let left = 5;
      const note = el("p", { class: "redirect-note", role: "status" });
      const link = el("a", { href: target, class: "button button-primary", text: "Continue now" });
      const tick = () => {
        note.textContent = `Taking you back to the recruitment site in ${left} s…`;
        if (left <= 0) {
          window.location.assign(target);
          return;
        }
        left -= 1;
        timer = setTimeout(tick, 1000);
      };
      children.push(note, el("div", { class: "actions" }, [link]));
      tick();
    }
    const view = simpleView(app, children);
    view.destroy = () => clearTimeout(timer);
    return view;
  }

  // Screened out by a check: thanks, the screen-out code and a link back to the recruiter;
  // never a rejection. step.instruction says the one thing to do on the recruiter's site
  // (submit the code where there is one, else return the study).
  function screenedOut(app, step) {
    const children = [el("h1", { text: "Thank you" }), richText(step.text)];
    const next = step.instruction ? el("p", { class: "next-step", text: step.instruction }) : null;
    if (step.code) {
      const code = el("code", { class: "screen-out-code", text: step.code });
      const copy = button("Copy code", "button-secondary button-small", { "data-action": "copy" });
      copy.addEventListener("click", async () => {
        try {
          await navigator.clipboard.writeText(step.code);
          copy.textContent = "Copied";
        } catch (err) {
          copy.textContent = "Select the code to copy it";
        }
      });
      children.push(el("p", { text: "Your screen-out code:" }), el("div", { class: "code-row" }, [code, copy]));
    }
    if (next) children.push(next);
    const target = step.url ? safeRedirect(step.url) : null;
    if (target) {
      const label = step.code && step.recruiter === "prolific" ? "Submit the code on Prolific" : "Back to the recruitment site";
      children.push(el("div", { class: "actions" }, [el("a", { href: target, class: "button button-primary", text: label })]));
    }
    const view = simpleView(app, children);
    app.firstElementChild.dataset.stepKind = "screened_out";
    return view;
  }

  function declined(app, step) {
    return simpleView(app, [
      el("h1", { text: "Thank you" }),
      richText(step.text || "You chose not to take part. Nothing more is stored."),
      el("p", { class: "next-step", text: step.instruction || "You can close this page now." }),
    ]);
  }

  // ---- A/B sub-queries (practice and learning) ------------------------------------------------

  function choice(app, step, ctx, submit) {
    const words = worldWords(ctx.state);
    const trial = trialLog(ctx);
    const log = trial.log;
    const isCheck = step.kind === "check";
    const order = step.left === "B" ? ["B", "A"] : ["A", "B"];
    const status = statusLine();
    let unlockedAt = null;
    let replays = 0;
    let sent = false;
    let slowNote = null;

    const context = clipCard(step.context, "What happened so far", ctx.clipSpeed, "context-card");
    const replayContext = button("Replay", "button-secondary button-small", { "data-action": "replay-context" });
    context.card.appendChild(el("div", { class: "card-controls" }, [replayContext]));
    trial.watch(context.player, "context");

    const options = order.map((option, i) => {
      const label = i === 0 ? "A" : "B";
      const side = i === 0 ? "left" : "right";
      const c = clipCard(step.options[option], `Option ${label}`, ctx.clipSpeed, "option-card");
      const choose = button(`Choose ${label}`, "button-primary button-choose", {
        "data-action": "choose",
        "data-label": label,
        disabled: true,
      });
      c.card.dataset.option = option;
      c.card.dataset.side = side;
      trial.watch(c.player, option);
      c.card.appendChild(el("div", { class: "card-controls" }, [choose]));
      return Object.assign(c, { option, label, side, choose });
    });
    const players = options.map((o) => o.player);
    // Studies with weak_answers on offer a third answer per sub-query (tree option "S").
    const same = step.weak_answer
      ? button("About the same", "button-secondary button-same", { "data-action": "same", disabled: true })
      : null;
    const choosers = same ? [...options.map((o) => o.choose), same] : options.map((o) => o.choose);
    const replayOptions = button("Replay A and B", "button-secondary", { "data-action": "replay-options" });
    const optionsBox = el("div", { class: "options" }, options.map((o) => o.card));

    const setReplays = (on) => {
      replayContext.disabled = replayOptions.disabled = !on;
    };
    const stopAll = () => [context.player, ...players].forEach((p) => p.stop());
    const unlock = () => {
      if (unlockedAt !== null || !players.every((p) => p.watched)) return;
      unlockedAt = performance.now();
      log("unlock");
      section.classList.add("is-unlocked");
      choosers.forEach((b) => (b.disabled = false));
      status.textContent = same
        ? `${words.question} Choose A or B, or About the same.`
        : isCheck ? `${step.question} Choose A or B.` : `${words.question} Choose A or B.`;
    };
    const narrow = window.matchMedia("(max-width: 760px)");
    // Wide clips (a landscape scene) stack the context above the options on any screen.
    const wide = context.card.classList.contains("is-wide-clip");
    const playOptions = async () => {
      context.card.classList.remove("is-active");
      optionsBox.classList.add("is-active");
      // On a phone (or with wide clips) the options are below the context: bring both into view.
      if (narrow.matches || wide) optionsBox.scrollIntoView({ block: "start", behavior: "smooth" });
      const ended = await playInSync(players);
      optionsBox.classList.remove("is-active");
      if (ended.every(Boolean)) log("options_end");
      unlock();
    };

    async function intro() {
      setReplays(false);
      status.textContent = "Watch what happened so far…";
      context.card.classList.add("is-active");
      await context.player.play();
      log("context_end");
      status.textContent = "Now watch both ways it could go on…";
      await playOptions();
      setReplays(true);
    }

    replayContext.addEventListener("click", async () => {
      stopAll();
      replays += 1;
      log("replay", { clip: "context" });
      if (wide) context.card.scrollIntoView({ block: "nearest", behavior: "smooth" });
      context.card.classList.add("is-active");
      await context.player.play();
      context.card.classList.remove("is-active");
    });
    replayOptions.addEventListener("click", () => {
      stopAll();
      replays += 1;
      log("replay", { clip: "options" });
      playOptions();
    });

    function choose(o, via) {
      if (unlockedAt === null || sent) return;
      sent = true;
      stopAll();
      choosers.forEach((b) => (b.disabled = true));
      if (o.card) o.card.classList.add("is-chosen");
      log("choose", { option: o.option, side: o.side, via });
      status.textContent = "Saving your answer…";
      slowNote = setTimeout(() => (status.textContent = "Preparing your next clips…"), 1500);
      submit({ choice: o.option, rt_ms: Math.round(performance.now() - unlockedAt), replays, events: trial.finish() });
    }
    if (same) same.addEventListener("click", () => choose({ option: "S", side: null, card: null }, "button"));
    for (const o of options) {
      o.choose.addEventListener("click", () => choose(o, "button"));
      o.card.addEventListener("click", (event) => {
        if (!event.target.closest("button")) choose(o, "card");
      });
    }

    const HEADINGS = { practice: words.practiceQuestion, check: step.question };
    const heading = HEADINGS[step.kind] || words.question;
    const section = el(
      "section",
      {
        class: "query",
        "data-step-kind": step.kind,
        "data-query-index": step.query_index,
        "data-subquery": step.subquery,
        "data-left": step.left,
        "data-check-index": isCheck ? step.check_index : null,
      },
      [
        el("div", { class: "query-head" }, [
          el("h1", { text: heading }),
          step.kind === "practice"
            ? el("p", { class: "practice-note", text: "This is a practice question; its answer is not used." })
            : null,
          isCheck ? el("p", { class: "practice-note check-note", text: step.note || "" }) : null,
          el("p", {
            class: "hint",
            text: words.hint,
          }),
          legend(words),
        ]),
        el("div", { class: "query-grid" }, [context.card, optionsBox]),
        el("div", { class: "query-actions" }, same ? [replayOptions, same, status] : [replayOptions, status]),
      ],
    );
    if (wide) section.classList.add("is-wide");
    app.appendChild(section);
    intro();
    return {
      destroy() {
        clearTimeout(slowNote);
        stopAll();
        trial.destroy();
      },
      enable() {
        clearTimeout(slowNote);
        sent = false;
        options.forEach((o) => o.card.classList.remove("is-chosen"));
        choosers.forEach((b) => (b.disabled = unlockedAt === null));
      },
    };
  }

  function check(app, step, ctx) {
    return choice(app, step, ctx, (a) =>
      ctx.act("POST", "/participant/checks", { check_index: step.check_index, choice: a.choice, rt_ms: a.rt_ms, events: a.events }),
    );
  }

  function practice(app, step, ctx) {
    return choice(app, step, ctx, (a) => ctx.act("POST", "/participant/advance", { choice: a.choice, rt_ms: a.rt_ms, events: a.events }));
  }

  function subquery(app, step, ctx) {
    return choice(app, step, ctx, (a) =>
      ctx.act("POST", "/participant/answers", Object.assign({ query_index: step.query_index, subquery: step.subquery }, a)),
    );
  }

  // ---- rating items ---------------------------------------------------------------------------

  function lowerFirst(text) {
    return text.charAt(0).toLowerCase() + text.slice(1);
  }

  function scale(index, prompt, min, max, onChange) {
    const choices = [];
    for (let v = min; v <= max; v++) {
      const input = el("input", { type: "radio", name: `rating-${index}`, value: v, id: `rating-${index}-${v}` });
      input.addEventListener("change", onChange);
      choices.push(el("label", { class: "scale-choice", for: `rating-${index}-${v}` }, [input, el("span", { text: String(v) })]));
    }
    return el("fieldset", { class: "scale" }, [
      el("legend", { class: "scale-prompt", text: prompt }),
      el("div", { class: "scale-choices" }, choices),
      el("div", { class: "scale-ends", "aria-hidden": "true" }, [
        el("span", { text: "strongly disagree" }),
        el("span", { text: "strongly agree" }),
      ]),
    ]);
  }

  // Unsent ratings and "watched" marks of the current rating item survive a reload (issue 11,
  // item 8): kept in sessionStorage under the item's opaque clip ids until the item is sent.
  const ratingStore = {
    key: (step) => `rdyn:rating:${step.item_index}:${step.clips.map((c) => c.id).join(",")}`,
    load(step) {
      try {
        return JSON.parse(sessionStorage.getItem(this.key(step)) || "null");
      } catch (err) {
        return null;
      }
    },
    save(step, value) {
      try {
        sessionStorage.setItem(this.key(step), JSON.stringify(value));
      } catch (err) {
        // Private mode without storage: a reload then starts the item afresh.
      }
    },
    clear(step) {
      try {
        sessionStorage.removeItem(this.key(step));
      } catch (err) {
        // nothing stored
      }
    },
  };

  function rating(app, step, ctx) {
    const saved = ratingStore.load(step) || {};
    const started = Number(saved.started) > 0 ? Number(saved.started) : Date.now();
    const words = worldWords(ctx.state);
    // The server's prompt, unless it is the driving default sent for another world.
    const drivingDefault = step.prompt === DRIVING_WORDS.ratingPrompt && words.ratingPrompt !== DRIVING_WORDS.ratingPrompt;
    const prompt = (!drivingDefault && step.prompt) || words.ratingPrompt;
    const min = (step.scale && step.scale.min) || 1;
    const max = (step.scale && step.scale.max) || 7;
    const status = statusLine();
    const submitButton = button("Submit ratings", "button-primary", { "data-action": "submit-ratings", disabled: true });
    let sequence = 0;
    let sent = false;

    const trial = trialLog(ctx);
    const demo = clipCard(step.demo, "What happened so far", ctx.clipSpeed, "context-card");
    const replayDemo = button("Replay", "button-secondary button-small", { "data-action": "replay-demo" });
    demo.card.appendChild(el("div", { class: "card-controls" }, [replayDemo]));
    trial.watch(demo.player, "demo");

    const items = step.clips.map((clip, i) => {
      const c = clipCard(clip, `${words.ratingItem} ${i + 1}`, ctx.clipSpeed, "rating-card");
      const play = button("Play", "button-secondary button-small", { "data-action": "play" });
      const badge = el("span", { class: "watched-badge", text: "Not watched yet" });
      c.card.dataset.ratingId = String(clip.id);
      trial.watch(c.player, String(clip.id));
      c.card.appendChild(el("div", { class: "card-controls" }, [play, badge]));
      c.card.appendChild(scale(i, `${words.ratingItem} ${i + 1}: ${prompt}`, min, max, update));
      return Object.assign(c, { id: String(clip.id), play, badge });
    });
    const all = [demo, ...items];
    const stopAll = () => all.forEach((c) => c.player.stop());

    function ratings() {
      const out = {};
      for (const item of items) {
        const checked = item.card.querySelector("input:checked");
        if (checked) out[item.id] = Number(checked.value);
      }
      return out;
    }

    function remember() {
      const watched = items.filter((i) => i.player.watched).map((i) => i.id);
      ratingStore.save(step, { started, ratings: ratings(), watched, demo: demo.player.watched });
    }

    function restore() {
      const marks = new Set(saved.watched || []);
      const given = saved.ratings || {};
      for (const item of items) {
        if (marks.has(item.id)) item.player.endedCount = Math.max(1, item.player.endedCount);
        const value = given[item.id];
        const input = value && item.card.querySelector(`input[value="${Number(value)}"]`);
        if (input) input.checked = true;
      }
      if (saved.demo) demo.player.endedCount = Math.max(1, demo.player.endedCount);
      return marks.size > 0 || saved.demo;
    }

    function update() {
      remember();
      const unwatched = items.filter((i) => !i.player.watched).length;
      const unrated = items.length - Object.keys(ratings()).length;
      for (const item of items) {
        item.badge.textContent = item.player.watched ? "Watched ✓" : "Not watched yet";
        item.card.classList.toggle("is-watched", item.player.watched);
      }
      const ready = unwatched === 0 && unrated === 0;
      submitButton.disabled = !ready || sent;
      if (!ready) {
        const parts = [];
        if (unwatched) parts.push(`watch ${unwatched} more clip${unwatched > 1 ? "s" : ""}`);
        if (unrated) parts.push(`rate ${unrated} more ${unrated > 1 ? words.ratingItems : lowerFirst(words.ratingItem)}`);
        status.textContent = `To continue, ${parts.join(" and ")}.`;
      } else {
        status.textContent = `All ${words.ratingItems} rated. You can change a rating before you submit.`;
      }
    }

    async function playOne(card) {
      stopAll();
      card.card.classList.add("is-active");
      const ended = await card.player.play();
      card.card.classList.remove("is-active");
      update();
      return ended;
    }

    // The demo, then each clip in turn (after a reload: only those not watched yet); any
    // manual play ends the automatic sequence.
    async function playSequence(cards) {
      const mine = ++sequence;
      for (const card of cards) {
        if (mine !== sequence) return;
        if (card !== demo) card.card.scrollIntoView({ block: "nearest" });
        const ended = await playOne(card);
        if (!ended || mine !== sequence) return;
      }
    }

    replayDemo.addEventListener("click", () => {
      sequence += 1;
      playOne(demo);
    });
    for (const item of items) {
      item.play.addEventListener("click", () => {
        sequence += 1;
        playOne(item);
      });
    }
    submitButton.addEventListener("click", () => {
      if (sent) return;
      sent = true;
      submitButton.disabled = true;
      stopAll();
      status.textContent = "Saving your ratings…";
      trial.log("submit");
      const body = { item_index: step.item_index, ratings: ratings(), rt_ms: Math.max(0, Date.now() - started), events: trial.finish() };
      ctx.act("POST", "/participant/ratings", body).then((ok) => {
        if (ok) ratingStore.clear(step);
      });
    });

    app.appendChild(
      el("section", { class: `rating${demo.card.classList.contains("is-wide-clip") ? " is-wide" : ""}`, "data-step-kind": "rating", "data-item-index": step.item_index }, [
        el("div", { class: "query-head" }, [
          el("h1", { text: words.ratingHeading }),
          el("p", {
            class: "hint",
            text: words.ratingHint(prompt),
          }),
          legend(words),
        ]),
        el("div", { class: "rating-grid" }, [demo.card, ...items.map((i) => i.card)]),
        el("div", { class: "query-actions" }, [submitButton, status]),
      ]),
    );
    const resumed = restore();
    update();
    playSequence(resumed ? items.filter((i) => !i.player.watched) : all);
    return {
      destroy() {
        stopAll();
        trial.destroy();
      },
      enable() {
        sent = false;
        update();
      },
    };
  }

  // ---- preparing: the server is still computing the next step (a rating item) --------------

  function preparing(app, step, ctx) {
    // Read the state again after 1 s, then less often (up to every 5 s): many participants can
    // wait at once, and each read costs the server a little. The server says what it is doing
    // (step.message); the page adds how long this has taken, so the wait is never a bare card.
    let timer = null;
    let ticker = null;
    let stopped = false;
    let delay = 1000;
    const since = Date.now();
    const poll = async () => {
      if (stopped) return;
      await ctx.act("GET", "/participant/state");
      delay = Math.min(5000, delay * 1.5);
      if (!stopped) timer = setTimeout(poll, delay);
    };
    const elapsed = el("p", { class: "preparing-elapsed muted", text: "" });
    const view = simpleView(app, [
      el("section", { "data-step-kind": "preparing" }, [
        el("h1", { text: "One moment" }),
        el("p", { class: "status", role: "status", "aria-live": "polite", text: "Preparing your next clips…" }),
        el("p", { class: "preparing-message", text: step.message || "" }),
        elapsed,
      ]),
    ]);
    ticker = setInterval(() => {
      const seconds = Math.round((Date.now() - since) / 1000);
      elapsed.textContent = seconds >= 3 ? `Working on it for ${seconds} s; this page updates by itself.` : "";
    }, 1000);
    timer = setTimeout(poll, 1000);
    view.destroy = () => {
      stopped = true;
      clearTimeout(timer);
      clearInterval(ticker);
    };
    return view;
  }

  window.RDYN.views = { consent, instructions, practice, subquery, check, rating, done, declined, screened_out: screenedOut, preparing };
})();
