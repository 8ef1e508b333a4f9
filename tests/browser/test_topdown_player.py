"""The top-down player (static/js/topdown.js) and the player factory (static/js/players.js).

In headless Chromium, a page served from the real static folder (a small local HTTP server)
lays out a query as the participant page does (app.css: the context card, options A and B)
with a synthetic ``rdyn-topdown/1`` hallway: walls, a floor, a bench, a goal zone, a dashed
marking, a robot (the ego, a rectangle labelled "you") and two pedestrians. The tests read the
drawn SVG back: every polygon, line and agent is there, seek(s) puts each agent where the
interpolated states say (headings the short way round), play() resolves true and fires
clipended, two players started together end in the same animation frame, and clips no player
can show get a visible message. Screenshots of a few frames (laptop and phone) go to
test-artifacts/.
"""

from __future__ import annotations

import functools
import math
import re
import threading
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer

import pytest

from tests.browser import harness

pytestmark = pytest.mark.timeout(120)

PAGE = """<!doctype html><html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<link rel="stylesheet" href="/static/css/app.css">
<script src="/static/js/playback.js" defer></script>
<script src="/static/js/clip.js" defer></script>
<script src="/static/js/topdown.js" defer></script>
<script src="/static/js/players.js" defer></script>
<script src="/static/js/view-kit.js" defer></script>
<script src="/static/js/views.js" defer></script>
</head><body class="participant"><main class="page">
<div id="app" class="app"></div><div id="extra"></div></main></body></html>"""

STEPS = 20
DT = 0.1


def hallway_clip(swerve: float = 0.6) -> dict:
    """A 12 m × 3.2 m hallway: the robot goes right, swerving by ``swerve`` m around a
    pedestrian walking towards it; a second pedestrian turns through heading ±π."""
    robot, ped1, ped2 = [], [], []
    for i in range(STEPS + 1):
        f = i / STEPS
        robot.append([0.8 + 10.4 * f, swerve * math.sin(math.pi * f), 0.5 * math.cos(math.pi * f)])
        ped1.append([10.5 - 6.0 * f, 0.7, math.pi])
        # heading alternates 3.0 / -3.0: the short way round passes through π, not 0
        ped2.append([6.0 + 0.02 * i, -1.0 + 0.05 * i, 3.0 if i % 2 == 0 else -3.0])
    return {
        "format": "rdyn-topdown/1",
        "dt": DT,
        "steps": STEPS,
        "t0": 0.0,
        "bounds": [0.0, -1.8, 12.0, 1.8],
        "scene": {
            "polygons": [
                {"kind": "floor", "points": [[0, -1.6], [12, -1.6], [12, 1.6], [0, 1.6]]},
                {"kind": "wall", "points": [[0, 1.6], [12, 1.6], [12, 1.8], [0, 1.8]]},
                {"kind": "wall", "points": [[0, -1.8], [12, -1.8], [12, -1.6], [0, -1.6]]},
                {"kind": "obstacle", "points": [[3, 1.1], [4.5, 1.1], [4.5, 1.6], [3, 1.6]]},
                {"kind": "zone", "points": [[11, -1.6], [12, -1.6], [12, 1.6], [11, 1.6]]},
                {"kind": "mat", "fill": "#d8c8f0", "points": [[1, -1.6], [2, -1.6], [2, -1.2]]},
            ],
            "lines": [
                {"kind": "marking", "dashed": True, "points": [[0.5, 0], [10.5, 0]]},
                {"kind": "wall", "points": [[7, -1.6], [7, -1.1]]},
            ],
        },
        "agents": [
            {
                "id": "robot",
                "role": "ego",
                "label": "you",
                "shape": {"kind": "rect", "length": 0.7, "width": 0.5},
                "states": robot,
            },
            {
                "id": "p1",
                "role": "other",
                "shape": {"kind": "circle", "radius": 0.25},
                "states": ped1,
            },
            {
                "id": "p2",
                "role": "other",
                "shape": {"kind": "circle", "radius": 0.25},
                "fill": "#c05020",
                "states": ped2,
            },
        ],
        "caption": "The robot crosses the hallway.",
        "features": {"names": [], "raw": [], "scaled": []},
    }


def state_at(states: list[list[float]], s: float) -> tuple[float, float, float]:
    """The interpolated [x, y, heading] at fractional step s (an independent implementation:
    positions linear, the heading by the signed angle difference in (−π, π])."""
    last = len(states) - 1
    if s <= 0:
        return tuple(states[0][:3])
    if s >= last:
        return tuple(states[last][:3])
    i = math.floor(s)
    f = s - i
    a, b = states[i], states[i + 1]
    d = math.atan2(math.sin(b[2] - a[2]), math.cos(b[2] - a[2]))
    return (a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f, a[2] + d * f)


class _Handler(SimpleHTTPRequestHandler):
    def do_GET(self) -> None:  # noqa: N802 (the http.server API)
        if self.path.split("?")[0] == "/page.html":
            body = PAGE.encode()
            self.send_response(200)
            self.send_header("content-type", "text/html; charset=utf-8")
            self.send_header("content-length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)
            return
        if not self.path.startswith("/static/"):
            self.send_error(404)
            return
        super().do_GET()

    def log_message(self, format: str, *args: object) -> None:  # noqa: A002
        pass


@pytest.fixture(scope="module")
def static_url():
    handler = functools.partial(_Handler, directory=str(harness.ROOT))
    server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}/page.html"
    server.shutdown()
    server.server_close()
    thread.join(timeout=10)


def open_page(new_page, url: str, viewport: dict = harness.LAPTOP):
    page = new_page(viewport=viewport)
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url)
    page.wait_for_function(
        "() => window.RDYN && window.RDYN.makePlayer && window.RDYN.TopDownPlayer"
    )
    return page, errors


MAKE = """([id, clip, speed]) => {
  window.players = window.players || {};
  const stage = document.createElement('div');
  stage.id = id;
  document.getElementById('extra').appendChild(stage);
  const p = window.RDYN.makePlayer(stage, clip, { speed, title: id });
  window.players[id] = p;
  return p.constructor.name;
}"""
AGENTS = """(id) => [...document.querySelectorAll(`#${id} .td-agent`)].map((g) => ({
  id: g.dataset.agentId, cls: g.getAttribute('class'),
  group: g.getAttribute('transform'), body: g.querySelector('.td-body').getAttribute('transform'),
  label: g.querySelector('.td-label') ? g.querySelector('.td-label').textContent : null }))"""


def drawn(page, stage: str) -> dict[str, tuple[float, float, float]]:
    """Each agent's drawn (x, world y, heading) read back from its SVG transforms."""
    out = {}
    for a in page.evaluate(AGENTS, stage):
        x, y = map(float, re.fullmatch(r"translate\((\S+) (\S+)\)", a["group"]).groups())
        deg = float(re.fullmatch(r"rotate\((\S+)\)", a["body"]).group(1))
        out[a["id"]] = (x, -y, math.radians(-deg))
    return out


def test_draws_the_scene_and_puts_agents_where_the_states_say(new_page, static_url, artifacts):
    page, errors = open_page(new_page, static_url)
    clip = hallway_clip()
    assert page.evaluate(MAKE, ["a", clip, 1]) == "TopDownPlayer"
    stage = page.locator("#a")
    assert stage.locator(".td-poly").count() == len(clip["scene"]["polygons"])
    assert stage.locator(".td-line").count() == len(clip["scene"]["lines"])
    assert stage.locator(".td-line.td-dashed").count() == 1
    assert (
        stage.locator(".td-poly-wall").count() == 2 and stage.locator(".td-poly-other").count() == 1
    )
    fill = "(el) => getComputedStyle(el).fill"
    assert stage.locator(".td-poly-other").evaluate(fill) == "rgb(216, 200, 240)"
    assert stage.locator('[data-agent-id="p2"] .td-shell').evaluate(fill) == "rgb(192, 80, 32)"
    assert stage.locator('[data-agent-id="p1"] .td-shell').evaluate(fill) == "rgb(232, 115, 26)"
    agents = page.evaluate(AGENTS, "a")
    assert sorted(a["id"] for a in agents) == ["p1", "p2", "robot"]
    ego = [a for a in agents if "td-ego" in a["cls"]]
    assert [a["id"] for a in ego] == ["robot"] and ego[0]["label"] == "you"
    assert stage.locator(".clip-caption").inner_text() == clip["caption"]
    assert "you" in stage.locator("svg").get_attribute("aria-label")
    states = {a["id"]: a["states"] for a in clip["agents"]}
    for s in (0, 3.5, 7.25, 12.9, STEPS):
        page.evaluate("(s) => window.players.a.seek(s)", s)
        got = drawn(page, "a")
        for name, st in states.items():
            want = state_at(st, s)
            assert got[name][0] == pytest.approx(want[0], abs=1e-3), (name, s)
            assert got[name][1] == pytest.approx(want[1], abs=1e-3), (name, s)
            turn = math.atan2(math.sin(got[name][2] - want[2]), math.cos(got[name][2] - want[2]))
            assert abs(turn) < 1e-3, (name, s, got[name][2], want[2])
        text = stage.locator(".clip-seconds").inner_text()
        assert text == f"{s * DT:.1f} s / {STEPS * DT:.1f} s"
    # heading 3.0 → −3.0 goes the short way (through π), not through 0
    page.evaluate("() => window.players.a.seek(0.5)")
    heading = drawn(page, "a")["p2"][2]
    assert math.cos(heading) < -0.999, heading
    assert errors == []


def test_play_ends_fires_clipended_and_players_in_sync_end_in_one_frame(new_page, static_url):
    page, errors = open_page(new_page, static_url)
    page.evaluate(MAKE, ["a", hallway_clip(0.6), 4])
    page.evaluate(MAKE, ["b", hallway_clip(-0.6), 4])
    result = page.evaluate(
        """async () => {
          let frame = 0;
          const count = () => { frame += 1; requestAnimationFrame(count); };
          requestAnimationFrame(count);
          const ended = {};
          for (const id of ['a', 'b']) {
            document.getElementById(id).addEventListener('clipended', () => { ended[id] = frame; });
          }
          const one = await window.players.a.play();
          const sync = await window.RDYN.playInSync([window.players.a, window.players.b]);
          const progress = document.querySelector('#b .clip-progress');
          return { one, sync, ended, plays: window.players.a.plays,
                   watched: window.players.b.watched,
                   progress: progress.getAttribute('aria-valuenow') };
        }"""
    )
    assert result["one"] is True and result["sync"] == [True, True]
    assert result["ended"]["a"] == result["ended"]["b"]
    assert result["plays"] == 2 and result["watched"] is True
    assert result["progress"] == f"{STEPS * DT:.1f}"
    stopped = page.evaluate(
        """async () => {
          const events = [];
          const box = document.getElementById('a');
          box.addEventListener('clipstopped', () => events.push('stopped'));
          const done = window.players.a.play();
          window.players.a.stop();
          return { ended: await done, events };
        }"""
    )
    assert stopped == {"ended": False, "events": ["stopped"]}
    assert errors == []


def test_clips_no_player_can_show_get_a_message(new_page, static_url):
    page, errors = open_page(new_page, static_url)
    driving = {
        "dt": 0.1,
        "ego": [[0, 0, math.pi / 2, 0.5]] * 5,
        "env": [[0.17, 0.3, math.pi / 2, 0.5]] * 5,
    }
    assert page.evaluate(MAKE, ["context", driving, 1]) == "ClipPlayer"
    assert (
        page.evaluate(MAKE, ["a", {"format": "rdyn-hologram/2", "dt": 0.1, "steps": 3}, 1])
        == "MessagePlayer"
    )
    message = page.locator("#a .player-message")
    assert "rdyn-hologram/2" in message.inner_text() and message.is_visible()
    assert page.evaluate("() => window.players.a.play()") is False
    # media.js is not loaded by this page: a media clip says so instead of crashing
    media = {
        "format": "rdyn-media/1",
        "kind": "video",
        "src": "/media/x/a.mp4",
        "dt": 0.1,
        "steps": 3,
    }
    assert page.evaluate(MAKE, ["b", media, 1]) == "MessagePlayer"
    assert "media.js" in page.locator("#b .player-message").inner_text()
    bad = hallway_clip()
    bad["agents"][1]["role"] = "ego"
    assert page.evaluate(MAKE, ["bad", bad, 1]) == "MessagePlayer"
    assert (
        'exactly one agent must have role "ego"'
        in page.locator("#bad .player-message").inner_text()
    )
    assert page.locator("#bad svg").count() == 0
    assert errors == []


WORLD = {
    "name": "hallway",
    "title": "Robot in a hallway",
    "renderer": "topdown",
    "text": {
        "agent": "the blue robot",
        "task": "Each clip shows a robot crossing a hallway with people in it.",
        "instructions": "Watch the robot.",
    },
}
RENDER = """([kind, step, world, speed]) => {
  window.acts = [];
  window.made = new Set();
  const proto = window.RDYN.TopDownPlayer.prototype;
  const seek = proto.seek;
  proto.seek = function (s) { window.made.add(this); return seek.call(this, s); };
  const ctx = { clipSpeed: speed, reloaded: false, state: world ? { world } : {},
                act: async (method, path, body) => {
                  window.acts.push([method, path, body]);
                  return true;
                } };
  window.RDYN.views[kind](document.getElementById('app'), step, ctx);
}"""


def subquery_step() -> dict:
    clips = [hallway_clip(0.0), hallway_clip(0.6), hallway_clip(-0.6)]
    for i, clip in enumerate(clips):
        clip.update(query=0, node=i, id=f"c{i}")
    return {
        "kind": "subquery",
        "query_index": 0,
        "subquery": 1,
        "left": "A",
        "context": clips[0],
        "options": {"A": clips[1], "B": clips[2]},
    }


def test_a_sub_query_of_another_world_uses_its_words_and_the_wide_layout(new_page, static_url):
    page, errors = open_page(new_page, static_url)
    page.evaluate(RENDER, ["subquery", subquery_step(), WORLD, 20])
    section = page.locator("section.query")
    assert "is-wide" in section.get_attribute("class")
    assert section.locator("h1").inner_text() == "Which continuation do you prefer?"
    assert section.locator(".hint").inner_text().startswith(WORLD["text"]["task"])
    assert section.locator(".legend").inner_text().split("\n") == ["You (the blue robot)", "Others"]
    assert section.locator(".topdown-player").count() == 3
    choose = section.locator('[data-action="choose"][data-label="A"]')
    page.wait_for_function("() => !document.querySelector('[data-action=\"choose\"]').disabled")
    assert (
        section.locator(".status").inner_text()
        == "Which continuation do you prefer? Choose A or B."
    )
    choose.click()
    acts = page.evaluate("() => window.acts")
    assert [a[:2] for a in acts] == [["POST", "/participant/answers"]] and acts[0][2][
        "choice"
    ] == "A"
    # the same page words for a state without a world, or the driving world: today's
    words = page.evaluate(
        """() => { const w = window.RDYN.viewKit;
          const text = { agent: 'the blue car' };
          const drive = { world: { name: 'driving', renderer: 'driving', text } };
          return [w.worldWords({}), w.worldWords(drive), w.DRIVING_WORDS].map((x) => [x.question,
            x.legendEgo, x.legendOther, x.ratingHeading, x.ratingItem, x.ratingItems, x.hint]); }"""
    )
    assert words[0] == words[1] == words[2]
    asking = page.evaluate(
        """() => {
          const text = { agent: 'the robot (blue)', task: 'Which would you rather it did?' };
          const world = { name: 'nav', renderer: 'topdown', text };
          const w = window.RDYN.viewKit.worldWords({ world });
          return [w.question, w.practiceQuestion, w.legendEgo, w.hint]; }"""
    )
    assert asking[:3] == [
        "Which would you rather it did?",
        "Practice: which would you rather it did?",
        "You: the robot (blue)",
    ]
    assert asking[3] == words[0][6]
    assert words[0][:2] == ["Which car would you rather ride in?", "You (the car you ride in)"]
    assert errors == []


def test_rating_and_instructions_of_another_world_use_its_words(new_page, static_url):
    page, errors = open_page(new_page, static_url)
    world = {**WORLD, "text": {**WORLD["text"], "rating_item": "robot"}}
    clips = [hallway_clip(0.6), hallway_clip(-0.6)]
    for i, clip in enumerate(clips):
        clip["id"] = f"r{i}"
    # the server's driving default prompt is not shown for another world
    prompt = "I would like to ride this car."
    step = {
        "kind": "rating",
        "item_index": 0,
        "demo": hallway_clip(),
        "clips": clips,
        "prompt": prompt,
    }
    page.evaluate(RENDER, ["rating", step, world, 20])
    section = page.locator("section.rating")
    assert "is-wide" in section.get_attribute("class")
    assert section.locator("h1").inner_text() == "How much do you like each continuation?"
    titles = section.locator(".rating-card .card-title").all_inner_texts()
    assert titles == ["Robot 1", "Robot 2"]
    assert (
        "Rate each robot on: “I like this continuation.”" in section.locator(".hint").inner_text()
    )
    page.evaluate("() => document.getElementById('app').replaceChildren()")
    # the instructions page shows the world's instructions when the study sends none
    page.evaluate(RENDER, ["instructions", {"kind": "instructions", "text": ""}, WORLD, 20])
    assert page.locator("section.panel .prose").inner_text() == WORLD["text"]["instructions"]
    assert errors == []


@pytest.mark.parametrize("name, viewport", [("laptop", harness.LAPTOP), ("phone", harness.PHONE)])
def test_screenshots_agents_visible_and_inside_the_box(
    new_page, static_url, artifacts, name, viewport
):
    page, errors = open_page(new_page, static_url, viewport)
    page.evaluate(RENDER, ["subquery", subquery_step(), WORLD, 20])
    page.wait_for_function("() => !document.querySelector('[data-action=\"choose\"]').disabled")
    for s in (0, 10, STEPS):
        page.evaluate("(s) => window.made.forEach((p) => p.seek(s))", s)
        # every agent lies inside its SVG box on screen and is at least 8 px across
        boxes = page.evaluate(
            """() => [...document.querySelectorAll('.topdown-svg')].map((svg) => {
              const box = svg.getBoundingClientRect();
              return [...svg.querySelectorAll('.td-shell, .td-label')].map((shape) => {
                const r = shape.getBoundingClientRect();
                return { inside: r.left >= box.left && r.right <= box.right && r.top >= box.top
                           && r.bottom <= box.bottom, size: Math.min(r.width, r.height) };
              });
            }).flat()"""
        )
        assert len(boxes) == 12 and all(b["inside"] for b in boxes), boxes
        assert min(b["size"] for b in boxes) >= 8, boxes
        page.screenshot(path=str(artifacts / f"topdown-{name}-step{s}.png"), full_page=True)
    assert errors == []
