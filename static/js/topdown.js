// SVG player for a generic top-down 2D clip, format "rdyn-topdown/1" (app/worlds/base.py):
// a static scene of polygons and lines, agents (circles or rectangles) moving over time.
//
// World coordinates: x to the right, y up; SVG's y axis points down, so world (x, y) is drawn
// at (x, -y). The camera is fixed: it shows the clip's `bounds` whole, centred, with the aspect
// ratio preserved; when the box has another shape the view widens (or heightens) around the
// bounds rather than letterboxing. Agents are drawn to scale, but never smaller than
// MIN_AGENT_PX on screen so that a small agent in a big scene stays visible; each has a heading
// marker (a pointed nose). The ego agent is blue with its label (e.g. "you"), the others
// orange unless the clip gives a fill. Between steps positions are interpolated linearly and
// headings the short way round. Strokes and labels keep their size in screen pixels.
// Same API and events as RDYN.ClipPlayer (clip.js): both extend RDYN.Playback (playback.js,
// load it first), which plays, stops and reports. Exposes window.RDYN.TopDownPlayer.

(function () {
  "use strict";

  if (!window.RDYN || !window.RDYN.Playback) throw new Error("topdown.js: load playback.js first");
  const { Playback } = window.RDYN;
  const { svgEl, htmlEl } = Playback;
  const FORMAT = "rdyn-topdown/1";
  const MARGIN = 0.04; // of the bounds' larger side, around the bounds
  const MIN_AGENT_PX = 5; // the smallest drawn radius (or half width) of an agent, in pixels
  const LABEL_PX = 14; // label font size in pixels
  const FALLBACK_PX_PER_UNIT = 20; // before the box has a size

  // The signed difference b − a of two angles, in (−π, π]: the short way round.
  function angleDelta(a, b) {
    const twoPi = 2 * Math.PI;
    let d = (b - a) % twoPi;
    if (d > Math.PI) d -= twoPi;
    if (d <= -Math.PI) d += twoPi;
    return d;
  }

  // State [x, y, heading] at fractional step s: linear in x and y, heading the short way round.
  function stateAt(states, s) {
    const last = states.length - 1;
    if (s <= 0) return states[0].slice(0, 3);
    if (s >= last) return states[last].slice(0, 3);
    const i = Math.floor(s);
    const f = s - i;
    const a = states[i];
    const b = states[i + 1];
    return [a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f, a[2] + angleDelta(a[2], b[2]) * f];
  }

  function finite(v) {
    return typeof v === "number" && Number.isFinite(v);
  }

  function points(list, where) {
    if (!Array.isArray(list) || list.length < 2) throw new Error(`${where}: points must be a list of at least 2 [x, y]`);
    return list.map((p, i) => {
      if (!Array.isArray(p) || !finite(p[0]) || !finite(p[1])) throw new Error(`${where}: point ${i} is not [x, y]`);
      return [p[0], p[1]];
    });
  }

  function pathData(pts, closed) {
    const d = pts.map((p, i) => `${i ? "L" : "M"} ${p[0]} ${-p[1]}`).join(" ");
    return closed ? `${d} Z` : d;
  }

  // A clear error (naming the key) for a clip this player cannot draw.
  function validate(clip) {
    if (clip.format !== FORMAT) throw new Error(`format is ${JSON.stringify(clip.format)}, not ${FORMAT}`);
    const b = clip.bounds;
    if (!Array.isArray(b) || b.length !== 4 || !b.every(finite) || b[2] <= b[0] || b[3] <= b[1]) {
      throw new Error("bounds must be [x_min, y_min, x_max, y_max] with x_max > x_min and y_max > y_min");
    }
    if (!Array.isArray(clip.agents) || !clip.agents.length) throw new Error("agents must be a non-empty list");
    const egos = clip.agents.filter((a) => a && a.role === "ego").length;
    if (egos !== 1) throw new Error(`exactly one agent must have role "ego" (found ${egos})`);
    clip.agents.forEach((a, i) => {
      const where = `agents[${i}]`;
      if (!Array.isArray(a.states) || !a.states.length) throw new Error(`${where}.states must be a non-empty list`);
      a.states.forEach((s, j) => {
        if (!Array.isArray(s) || s.length < 3 || !finite(s[0]) || !finite(s[1]) || !finite(s[2])) {
          throw new Error(`${where}.states[${j}] is not [x, y, heading]`);
        }
      });
      const shape = a.shape || {};
      if (shape.kind === "circle" ? !(shape.radius > 0) : shape.kind === "rect" ? !(shape.length > 0 && shape.width > 0) : true) {
        throw new Error(`${where}.shape must be {kind: "circle", radius > 0} or {kind: "rect", length > 0, width > 0}`);
      }
    });
  }

  // Polygon and line kinds with a default style in app.css (.td-poly-KIND / .td-line-KIND).
  const POLYGON_KINDS = new Set(["wall", "floor", "obstacle", "zone"]);
  const LINE_KINDS = new Set(["wall", "marking", "zone", "obstacle"]);

  function kindClass(prefix, kind, known) {
    const k = String(kind || "");
    return known.has(k) ? `${prefix}-${k}` : `${prefix}-other`;
  }

  class TopDownPlayer extends Playback {
    // container: an element the player fills; clip: rdyn-topdown/1 JSON; options: {speed, title}.
    constructor(container, clip, options = {}) {
      validate(clip);
      super(container, clip, options, "Clip");
      const rows = Math.max(...clip.agents.map((a) => a.states.length));
      this.lastStep = Number.isInteger(clip.steps) && clip.steps >= 0 ? clip.steps : rows - 1;
      this.duration = this.lastStep * this.dt; // seconds of simulated time
      this.pxPerUnit = FALLBACK_PX_PER_UNIT;
      this._build();
      this.seek(0);
    }

    _build() {
      const [x0, y0, x1, y1] = this.clip.bounds;
      this.bounds = { x: x0, y: -y1, width: x1 - x0, height: y1 - y0 }; // in SVG coordinates
      const root = htmlEl("div", "clip-player topdown-player", this.container);
      this.root = root;
      root.dataset.format = FORMAT;
      const ego = this.clip.agents.find((a) => a.role === "ego");
      const egoName = ego.label ? `the blue one labelled “${ego.label}”` : "the blue one";
      const svg = svgEl(
        "svg",
        {
          class: "clip-svg topdown-svg",
          preserveAspectRatio: "xMidYMid meet",
          role: "img",
          "aria-label": `${this.title}: top-down view of the scene; ${egoName} is you`,
        },
        root,
      );
      svgEl("title", {}, svg).textContent = this.title;
      this.svg = svg;
      // The box takes the bounds' shape (with its margin) until CSS limits its height.
      const m = MARGIN * Math.max(this.bounds.width, this.bounds.height);
      svg.style.aspectRatio = `${this.bounds.width + 2 * m} / ${this.bounds.height + 2 * m}`;
      this.background = svgEl("rect", { class: "td-background" }, svg);
      this._drawScene(svgEl("g", { class: "td-scene" }, svg));
      const agentLayer = svgEl("g", { class: "td-agents" }, svg);
      // Others first, the ego on top.
      const order = [...this.clip.agents].sort((a, b) => (a.role === "ego") - (b.role === "ego"));
      this.agents = order.map((a) => this._drawAgent(agentLayer, a));
      if (this.clip.caption) htmlEl("p", "clip-caption", root, String(this.clip.caption));

      this._buildTime(root);
      this._setView(this.bounds.width * FALLBACK_PX_PER_UNIT, this.bounds.height * FALLBACK_PX_PER_UNIT);
      this._observeResize(svg);
    }

    _drawScene(g) {
      const scene = this.clip.scene || {};
      (scene.polygons || []).forEach((poly, i) => {
        const pts = points(poly.points, `scene.polygons[${i}]`);
        const el = svgEl("path", {
          class: `td-poly ${kindClass("td-poly", poly.kind, POLYGON_KINDS)}`,
          d: pathData(pts, true),
          "data-kind": poly.kind || "",
        }, g);
        if (poly.fill) el.style.fill = String(poly.fill); // inline: over the kind's CSS
      });
      (scene.lines || []).forEach((line, i) => {
        const pts = points(line.points, `scene.lines[${i}]`);
        const el = svgEl("path", {
          class: `td-line ${kindClass("td-line", line.kind, LINE_KINDS)}${line.dashed ? " td-dashed" : ""}`,
          d: pathData(pts, false),
          fill: "none",
          "data-kind": line.kind || "",
        }, g);
        if (line.stroke) el.style.stroke = String(line.stroke);
      });
    }

    // An agent centred on the origin pointing along +x before rotation (heading 0 is +x); the
    // body is redrawn by _sizeAgent when the scale changes (the minimum on-screen size).
    _drawAgent(layer, agent) {
      const ego = agent.role === "ego";
      const g = svgEl("g", { class: `td-agent ${ego ? "td-ego" : "td-other"}`, "data-agent-id": String(agent.id) }, layer);
      const body = svgEl("g", { class: "td-body" }, g);
      const shell = svgEl(agent.shape.kind === "circle" ? "circle" : "rect", { class: "td-shell" }, body);
      if (agent.fill) shell.style.fill = String(agent.fill);
      const nose = svgEl("path", { class: "td-heading" }, body);
      let label = null;
      if (agent.label) {
        label = svgEl("text", { class: "td-label" }, g);
        label.textContent = String(agent.label);
      }
      return { agent, group: g, body, shell, nose, label, ego };
    }

    // Half extents of the drawn body (world units), at least MIN_AGENT_PX on screen.
    _halfSize(agent) {
      const min = MIN_AGENT_PX / this.pxPerUnit;
      const s = agent.shape;
      if (s.kind === "circle") return { hl: Math.max(s.radius, min), hw: Math.max(s.radius, min) };
      const scale = Math.max(1, min / (s.width / 2));
      return { hl: (s.length / 2) * scale, hw: (s.width / 2) * scale };
    }

    _sizeAgent(a) {
      const { hl, hw } = this._halfSize(a.agent);
      if (a.agent.shape.kind === "circle") {
        a.shell.setAttribute("r", hl.toFixed(5));
        // A triangle from near the centre to the rim, pointing along the heading.
        a.nose.setAttribute("d", `M ${hl * 0.95} 0 L ${hl * 0.1} ${-hl * 0.5} L ${hl * 0.1} ${hl * 0.5} Z`);
      } else {
        Object.entries({ x: -hl, y: -hw, width: 2 * hl, height: 2 * hw, rx: hw * 0.35 }).forEach(([k, v]) =>
          a.shell.setAttribute(k, v.toFixed(5)),
        );
        a.nose.setAttribute("d", `M ${hl * 0.95} 0 L ${hl * 0.45} ${-hw * 0.6} L ${hl * 0.45} ${hw * 0.6} Z`);
      }
      a.radius = Math.hypot(hl, hw);
      if (a.label) a.label.setAttribute("font-size", (LABEL_PX / this.pxPerUnit).toFixed(5));
    }

    // The SVG viewBox: the bounds with a margin, widened to the box's aspect (centred).
    _setView(boxWidth, boxHeight) {
      const b = this.bounds;
      const m = MARGIN * Math.max(b.width, b.height);
      let w = b.width + 2 * m;
      let h = b.height + 2 * m;
      if (boxWidth / boxHeight > w / h) w = (h * boxWidth) / boxHeight;
      else h = (w * boxHeight) / boxWidth;
      const view = { x: b.x + b.width / 2 - w / 2, y: b.y + b.height / 2 - h / 2, width: w, height: h };
      this.view = view;
      this.pxPerUnit = boxWidth / w;
      this.svg.setAttribute("viewBox", `${view.x} ${view.y} ${w} ${h}`);
      for (const [key, value] of Object.entries(view)) this.background.setAttribute(key, String(value));
      this.agents.forEach((a) => this._sizeAgent(a));
      if (this.step !== undefined) this.seek(this.step);
    }

    _fit() {
      const rect = this.svg.getBoundingClientRect();
      if (rect.width < 1 || rect.height < 1) return;
      this._setView(rect.width, rect.height);
    }

    // A label sits in its agent's (unrotated) group, centred on a spot beside the agent: above
    // it (SVG −y), else below, right or left, the first whose box stays in view and clear of
    // every other agent. at: the agents' SVG positions [x, y] this frame.
    _placeLabel(a, at) {
      if (!a.label) return;
      const gap = 3 / this.pxPerUnit;
      const h = LABEL_PX / this.pxPerUnit;
      const w = 0.62 * h * a.label.textContent.length + gap;
      const [x, y] = at.get(a);
      const r = a.radius;
      const spots = [
        [0, -r - gap - h / 2],
        [0, r + gap + h / 2],
        [r + gap + w / 2, 0],
        [-r - gap - w / 2, 0],
      ];
      const v = this.view;
      const clear = ([dx, dy]) => {
        const [cx, cy] = [x + dx, y + dy];
        if (cx - w / 2 < v.x || cx + w / 2 > v.x + v.width || cy - h / 2 < v.y || cy + h / 2 > v.y + v.height) return false;
        for (const [b, [bx, by]] of at) {
          if (b === a) continue;
          const nx = Math.max(cx - w / 2, Math.min(bx, cx + w / 2));
          const ny = Math.max(cy - h / 2, Math.min(by, cy + h / 2));
          if (Math.hypot(nx - bx, ny - by) < b.radius + gap) return false;
        }
        return true;
      };
      const [dx, dy] = spots.find(clear) || spots[0];
      a.label.setAttribute("x", dx.toFixed(5));
      a.label.setAttribute("y", dy.toFixed(5));
    }

    // Draw the clip at fractional step s.
    seek(s) {
      const at = new Map();
      for (const a of this.agents) {
        const [x, wy, heading] = stateAt(a.agent.states, s);
        const y = -wy;
        at.set(a, [x, y]);
        a.group.setAttribute("transform", `translate(${x.toFixed(4)} ${y.toFixed(4)})`);
        a.body.setAttribute("transform", `rotate(${((-heading * 180) / Math.PI).toFixed(2)})`);
      }
      for (const a of this.agents) this._placeLabel(a, at);
      this._showTime(this._timeAt(s));
      this.step = s;
    }
  }

  TopDownPlayer.stateAt = stateAt; // for tests and tools: the interpolation the player draws
  window.RDYN = Object.assign(window.RDYN || {}, { TopDownPlayer });
})();
