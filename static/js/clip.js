// SVG player for one driving clip (the JSON of app/driving/clips.py), seen from above.
//
// World coordinates: x across the road, y along it (+y is forward, drawn upwards). SVG's y
// axis points down, so world (x, y) is drawn at (x, -y). The camera keeps the road's axis: it
// is centred on the road across it (never pans sideways, so the whole road, shoulders
// included, is always in view) and follows the ego car along y only, so the ego car stays at
// a fixed height in the frame and the road moves past it. Cars are drawn to scale (the clip's
// car length × width) with a pointed bonnet showing their heading. A clip whose JSON flags a
// collision ("collision": {"any": true, "steps": [...]}) gets a red "collision" badge and red
// outlines on the cars at the overlapping steps.
// Playback (play, stop, events, the progress bar) is RDYN.Playback's (playback.js, load it
// first); exposes window.RDYN.ClipPlayer.

(function () {
  "use strict";

  if (!window.RDYN || !window.RDYN.Playback) throw new Error("clip.js: load playback.js first");
  const { Playback } = window.RDYN;
  const { svgEl, htmlEl } = Playback;
  // Visible window around the ego car, in road units (lane width is 0.17). The window takes
  // the shape of the player's box: its height is MAX_VIEW_HEIGHT when the box is tall enough
  // for MIN_PX_PER_UNIT, and shrinks (down to MIN_VIEW_HEIGHT) in short boxes such as stacked
  // options on a phone, so the road stays large enough to read. AHEAD of it lies ahead of the car.
  const MAX_VIEW_HEIGHT = 1.7;
  const MIN_VIEW_HEIGHT = 1.0;
  const MIN_VIEW_WIDTH = 0.8; // the road (edges at ±0.34) plus a margin of grass
  const MIN_PX_PER_UNIT = 220;
  const AHEAD = 0.62;
  const DASH = 0.12;
  const GAP = 0.12;
  const DEFAULT_ROAD = { lane_width: 0.17, lane_centres: [-0.17, 0, 0.17], edges: [-0.34, 0.34] };
  const DEFAULT_CAR = { length: 0.15, width: 0.075 };
  const LABEL_W = 0.1; // the "you" label's box (font-size 0.05 in app.css), with a margin
  const LABEL_H = 0.06;

  function lerp(a, b, f) {
    return a + (b - a) * f;
  }

  // State [x, y, θ, v] at fractional step s, linearly interpolated (θ is continuous in a clip).
  function stateAt(states, s) {
    const last = states.length - 1;
    if (s <= 0) return states[0];
    if (s >= last) return states[last];
    const i = Math.floor(s);
    const f = s - i;
    const a = states[i];
    const b = states[i + 1];
    return [lerp(a[0], b[0], f), lerp(a[1], b[1], f), lerp(a[2], b[2], f), lerp(a[3], b[3], f)];
  }

  class ClipPlayer extends Playback {
    // container: an element the player fills; clip: clip JSON; options: {speed, label, title}.
    constructor(container, clip, options = {}) {
      super(container, clip, options, "Driving clip");
      this.ego = clip.ego;
      this.env = clip.env || null;
      this.lastStep = this.ego.length - 1;
      this.duration = this.lastStep * this.dt; // seconds of simulated time
      this._build();
      this.seek(0);
    }

    _build() {
      const road = Object.assign({}, DEFAULT_ROAD, this.clip.road || {});
      const car = Object.assign({}, DEFAULT_CAR, this.clip.car || {});
      this.car = car;
      const root = htmlEl("div", "clip-player", this.container);
      this.root = root;
      const svg = svgEl(
        "svg",
        {
          class: "clip-svg",
          preserveAspectRatio: "xMidYMid meet",
          role: "img",
          "aria-label": `${this.title}: top-down view of a three-lane road; the blue car is you`,
        },
        root,
      );
      svgEl("title", {}, svg).textContent = this.title;
      this.grass = svgEl("rect", { class: "grass" }, svg);
      this.world = svgEl("g", { class: "world" }, svg);
      this._drawRoad(road);
      this.envCar = this.env ? this._drawCar("car car-env", car, null) : null;
      this.egoCar = this._drawCar("car car-ego", car, "you");
      this._drawOffscreenMarkers(svg);
      this._drawCollisionBadge(svg);

      this._buildTime(root);
      this.svg = svg;
      this._setView(1.0, MAX_VIEW_HEIGHT);
      this._observeResize(svg);
    }

    // The visible window: width × height road units, the ego car at the origin.
    _setView(width, height) {
      this.width = width;
      this.ahead = AHEAD * height;
      this.behind = height - this.ahead;
      const box = { x: -width / 2, y: -this.ahead, width, height };
      this.svg.setAttribute("viewBox", `${box.x} ${box.y} ${width} ${height}`);
      for (const [key, value] of Object.entries(box)) this.grass.setAttribute(key, String(value));
      if (this.badge) this.badge.setAttribute("transform", `translate(${box.x + 0.02} ${box.y + 0.02})`);
      if (this.step !== undefined) this.seek(this.step);
    }

    // Match the window to the shape of the drawn box (no letterboxing).
    _fit() {
      const rect = this.svg.getBoundingClientRect();
      if (rect.width < 1 || rect.height < 1) return;
      const height = Math.min(MAX_VIEW_HEIGHT, Math.max(MIN_VIEW_HEIGHT, rect.height / MIN_PX_PER_UNIT));
      const width = Math.max(MIN_VIEW_WIDTH, (height * rect.width) / rect.height);
      this._setView(width, height);
    }

    // Road surface between the outer lane lines, shoulders out to the road edges (the
    // road-boundary feature peaks at the edges), dashed lane lines; long enough for the clip.
    _drawRoad(road) {
      const ys = this.ego.map((s) => s[1]).concat(this.env ? this.env.map((s) => s[1]) : []);
      const y0 = Math.min(...ys) - MAX_VIEW_HEIGHT - 1;
      const y1 = Math.max(...ys) + MAX_VIEW_HEIGHT + 1;
      const w = road.lane_width;
      const centres = road.lane_centres;
      const left = Math.min(...centres) - w / 2;
      const right = Math.max(...centres) + w / 2;
      const [edgeL, edgeR] = [Math.min(...road.edges), Math.max(...road.edges)];
      const g = svgEl("g", { class: "road" }, this.world);
      const top = -y1;
      const len = y1 - y0;
      svgEl("rect", { class: "shoulder", x: edgeL, y: top, width: edgeR - edgeL, height: len }, g);
      svgEl("rect", { class: "asphalt", x: left, y: top, width: right - left, height: len }, g);
      for (const x of [edgeL, edgeR]) {
        svgEl("line", { class: "road-edge", x1: x, x2: x, y1: top, y2: -y0 }, g);
      }
      for (const x of [left, right]) {
        svgEl("line", { class: "lane-edge", x1: x, x2: x, y1: top, y2: -y0 }, g);
      }
      const sorted = [...centres].sort((a, b) => a - b);
      const phase = y0 - (((y0 % (DASH + GAP)) + DASH + GAP) % (DASH + GAP));
      for (let i = 0; i + 1 < sorted.length; i++) {
        const x = (sorted[i] + sorted[i + 1]) / 2;
        svgEl("line", {
          class: "lane-line",
          x1: x,
          x2: x,
          y1: -phase,
          y2: top,
          "stroke-dasharray": `${DASH} ${GAP}`,
        }, g);
      }
    }

    // A car centred on the origin, pointing along +x before rotation (θ = 0 is +x).
    _drawCar(className, car, label) {
      const g = svgEl("g", { class: className }, this.world);
      const body = svgEl("g", { class: "car-body" }, g);
      const L = car.length;
      const W = car.width;
      svgEl("rect", { class: "car-shell", x: -L / 2, y: -W / 2, width: L, height: W, rx: W * 0.22 }, body);
      svgEl("rect", {
        class: "car-windshield",
        x: L * 0.08,
        y: -W * 0.36,
        width: L * 0.16,
        height: W * 0.72,
        rx: W * 0.08,
      }, body);
      svgEl("rect", {
        class: "car-rear-window",
        x: -L * 0.36,
        y: -W * 0.32,
        width: L * 0.1,
        height: W * 0.64,
        rx: W * 0.06,
      }, body);
      // Pointed bonnet: the heading is visible even when the car is small.
      svgEl("path", {
        class: "car-heading",
        d: `M ${L * 0.5} 0 L ${L * 0.3} ${-W * 0.3} L ${L * 0.3} ${W * 0.3} Z`,
        fill: "#ffffff",
        "fill-opacity": 0.85,
      }, body);
      const outline = svgEl("rect", {
        class: "car-collision",
        x: -L / 2 - 0.006,
        y: -W / 2 - 0.006,
        width: L + 0.012,
        height: W + 0.012,
        rx: W * 0.3,
        fill: "none",
        stroke: "#d62020",
        "stroke-width": 0.012,
        visibility: "hidden",
      }, body);
      let text = null;
      if (label) {
        text = svgEl("text", { class: "car-label", x: 0, y: L / 2 + 0.05 }, g);
        text.textContent = label;
      }
      return { group: g, body, outline, label: text };
    }

    // Put the ego's label where it does not cover the other car: behind the ego car (below),
    // else ahead of it, else beside it on the side away from the other car. Offsets are in
    // the car group's frame (SVG y down); the label is LABEL_W × LABEL_H, anchored top-centre.
    _placeLabel(ego, env) {
      const text = this.egoCar.label;
      if (!text) return;
      const L = this.car.length;
      const W = this.car.width;
      const spots = [
        [0, L / 2 + 0.05],
        [0, -L / 2 - 0.05 - LABEL_H],
      ];
      if (env) {
        const away = env[0] >= ego[0] ? -1 : 1;
        spots.push([away * (W / 2 + 0.02 + LABEL_W / 2), -LABEL_H / 2]);
      }
      let chosen = spots[0];
      if (env) {
        const half = (s) => [
          (L / 2) * Math.abs(Math.cos(s[2])) + (W / 2) * Math.abs(Math.sin(s[2])),
          (L / 2) * Math.abs(Math.sin(s[2])) + (W / 2) * Math.abs(Math.cos(s[2])),
        ];
        const [hx, hy] = half(env).map((h) => h + 0.012); // the outline stroke and a gap
        const ex = env[0] - ego[0];
        const ey = -(env[1] - ego[1]); // SVG y of the other car relative to the ego
        const clear = ([x, y]) =>
          x + LABEL_W / 2 < ex - hx || x - LABEL_W / 2 > ex + hx || y + LABEL_H < ey - hy || y > ey + hy;
        chosen = spots.find(clear) || spots[spots.length - 1];
      }
      text.setAttribute("x", chosen[0].toFixed(4));
      text.setAttribute("y", chosen[1].toFixed(4));
    }

    // "collision" badge (top left) for clips flagged as colliding in their JSON.
    _drawCollisionBadge(svg) {
      const info = this.clip.collision || {};
      this.collisionSteps = new Set((info.steps || []).map(Number));
      this.hasCollision = Boolean(info.any) || this.collisionSteps.size > 0;
      this.badge = null;
      if (!this.hasCollision) return;
      this.root.classList.add("has-collision");
      this.root.dataset.collision = "true";
      const g = svgEl("g", { class: "collision-badge" }, svg);
      svgEl("rect", { x: 0, y: 0, width: 0.3, height: 0.075, rx: 0.015, fill: "#d62020" }, g);
      const text = svgEl("text", {
        x: 0.15,
        y: 0.052,
        "text-anchor": "middle",
        "font-size": 0.05,
        "font-weight": "bold",
        fill: "#ffffff",
      }, g);
      text.textContent = "collision";
      this.badge = g;
    }

    // Chevrons at the top/bottom edge when the other car is out of the frame.
    _drawOffscreenMarkers(svg) {
      this.markAhead = svgEl("g", { class: "offscreen offscreen-ahead", visibility: "hidden" }, svg);
      svgEl("path", { d: "M -0.04 0.04 L 0 0 L 0.04 0.04 Z" }, this.markAhead);
      this.markBehind = svgEl("g", { class: "offscreen offscreen-behind", visibility: "hidden" }, svg);
      svgEl("path", { d: "M -0.04 -0.04 L 0 0 L 0.04 -0.04 Z" }, this.markBehind);
    }

    _placeCar(car, state) {
      const [x, y, theta] = state;
      const deg = (-theta * 180) / Math.PI;
      car.group.setAttribute("transform", `translate(${x.toFixed(4)} ${(-y).toFixed(4)})`);
      car.body.setAttribute("transform", `rotate(${deg.toFixed(2)})`);
    }

    // Draw the clip at fractional step s. World y is drawn at -y; the world group is shifted by
    // the camera so the ego car stays at the frame's origin along y. Across the road the camera
    // never moves: x = 0 (the road's axis) is always the middle of the frame.
    seek(s) {
      const ego = stateAt(this.ego, s);
      const cameraY = ego[1];
      const cameraX = 0;
      this.world.setAttribute("transform", `translate(0 ${cameraY.toFixed(4)})`);
      this._placeCar(this.egoCar, ego);
      const colliding = this.hasCollision && this.collisionSteps.has(Math.round(s));
      this.egoCar.outline.setAttribute("visibility", colliding ? "visible" : "hidden");
      this._placeLabel(ego, this.envCar ? stateAt(this.env, s) : null);
      if (this.envCar) {
        const env = stateAt(this.env, s);
        this._placeCar(this.envCar, env);
        this.envCar.outline.setAttribute("visibility", colliding ? "visible" : "hidden");
        const dy = env[1] - cameraY;
        const margin = this.car.length / 2;
        const ahead = dy - margin > this.ahead;
        const behind = dy + margin < -this.behind;
        const edge = this.width / 2 - 0.05;
        const mx = Math.max(-edge, Math.min(edge, env[0] - cameraX));
        this.markAhead.setAttribute("visibility", ahead ? "visible" : "hidden");
        this.markAhead.setAttribute("transform", `translate(${mx} ${-this.ahead + 0.02})`);
        this.markBehind.setAttribute("visibility", behind ? "visible" : "hidden");
        this.markBehind.setAttribute("transform", `translate(${mx} ${this.behind - 0.02})`);
      }
      this._showTime(this._timeAt(s));
      this.step = s;
    }
  }

  window.RDYN = Object.assign(window.RDYN || {}, { ClipPlayer });
})();
