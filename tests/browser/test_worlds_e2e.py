"""Studies of other worlds end to end in real Chromium (issue 30, "Done when"): a navigation
study, a study on an imported trajectory database (examples/imported-task) and one on an
imported video database (WebM clips written here with PyAV). As a participant: consent,
instructions, practice, the hierarchical queries, one rating item, the completion code. On
every sub-query the page is watched: both options start on one clock and show the same clip
time while they play (and end together when equally long), the choice unlocks only after both
ended, and a reload mid-query comes back to the same sub-query. One server for all three."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import yaml
from playwright.sync_api import expect

from tests.browser import harness
from tests.browser.participant import Participant

pytestmark = pytest.mark.timeout(600)  # a hang catcher, generous for a busy machine

ROOT = Path(__file__).resolve().parents[2]
N_QUERIES = 2
STUDY = {"n_queries": N_QUERIES, "n_ratings": 1, "samples": 200, "subqueries": 2}
MEDIA_URL = re.compile(r"^/media/[0-9a-f]{64}/")
DRIVING_WORDS = re.compile(r"\b(cars?|ride|drive|driving)\b", re.IGNORECASE)

# Records, per step (kind:query:subquery), the players' events and the choice's unlock in
# the order they happen, and samples the option players between frames (a task, not a frame
# callback, so every player has drawn the frame): their clip time and state.
RECORDER_JS = """(() => {
  const rec = (window.__rdyn = { log: [], samples: [] });
  const keyOf = (el) => {
    const s = el && el.closest && el.closest("section.query");
    return s ? `${s.dataset.stepKind}:${s.dataset.queryIndex}:${s.dataset.subquery}` : null;
  };
  const sideOf = (el) => {
    const card = el.closest(".option-card");
    return card ? card.dataset.side : el.closest(".context-card") ? "context" : "other";
  };
  for (const type of ["clipstart", "clipended", "clipstopped"]) {
    document.addEventListener(type, (e) => {
      rec.log.push({ type, key: keyOf(e.target), side: sideOf(e.target), t: performance.now() });
    }, true);
  }
  new MutationObserver((mutations) => {
    for (const m of mutations) {
      const b = m.target;
      if (b.matches("button[data-action=choose]") && !b.disabled) {
        const t = performance.now();
        rec.log.push({ type: "unlock", key: keyOf(b), side: b.dataset.label, t });
      }
    }
  }).observe(document, { subtree: true, attributes: true, attributeFilter: ["disabled"] });
  setInterval(() => {
    const section = document.querySelector("section.query:not([data-stale])");
    const cards = section ? [...section.querySelectorAll(".option-card")] : [];
    if (cards.length !== 2) return;
    const st = cards.map((c) => {
      const player = c.querySelector(".clip-player");
      const bar = c.querySelector("[role=progressbar]");
      return {
        media: player.classList.contains("media-player"),
        playing: player.classList.contains("is-playing"),
        ended: player.classList.contains("has-ended"),
        now: Number(bar && bar.getAttribute("aria-valuenow")),
        max: Number(bar && bar.getAttribute("aria-valuemax")),
      };
    });
    if (st.some((s) => s.playing)) rec.samples.push({ key: keyOf(section), st });
  }, 4);
})();"""

# What each card of the A/B step on screen shows: its player and what it drew.
CARDS_JS = """() => [...document.querySelectorAll(
    "section.query:not([data-stale]) .context-card, section.query:not([data-stale]) .option-card")]
  .map((card) => {
    const bar = card.querySelector("[role=progressbar]");
    const video = card.querySelector("video");
    return {
      side: card.dataset.side || "context",
      topdown: !!card.querySelector("svg.topdown-svg"),
      egos: card.querySelectorAll(".td-agent.td-ego").length,
      agents: card.querySelectorAll(".td-agent").length,
      video: video ? { src: video.getAttribute("src"), time: video.currentTime,
                       duration: video.duration, ready: video.readyState } : null,
      canvas: !!card.querySelector("canvas.media-frames"),
      unavailable: !!card.querySelector(".player-unavailable"),
      now: Number(bar.getAttribute("aria-valuenow")),
      max: Number(bar.getAttribute("aria-valuemax")),
    };
  })"""

STATE_JS = """() => fetch("/api/v1/participant/state", { credentials: "same-origin" })
  .then((r) => r.json())"""


# --- the databases, built in the test ---------------------------------------------------------


def navigation_db(folder: Path) -> Path:
    from app.navigation.cli import build_queries

    out = folder / "navigation.npz"
    assert build_queries(["--n", "12", "--seed", "1", "--out", str(out)]) == 0
    return out


def import_spec(spec: Path, out: Path) -> Path:
    from app.imported.cli import import_queries

    assert import_queries([str(spec), "--out", str(out)]) == 0
    return out


VIDEO = {"fps": 10, "frames": 20, "size": (160, 90)}
# A disc's path per node of a query (heap order): q0 from the left to the middle, then up or down.
PATHS = [((10, 45), (80, 45))] + [((80, 45), (150, 10 if n % 2 else 80)) for n in range(1, 7)]
COLOURS = [(230, 230, 230), (60, 110, 220), (230, 120, 40)] + [(90, 170, 90)] * 4


def write_video(path: Path, query: int, node: int) -> None:
    """A small WebM (VP8) of a disc moving across a dark field, labelled "q{query} n{node}"."""
    av = pytest.importorskip("av")
    from PIL import Image, ImageDraw

    (w, h), frames = VIDEO["size"], VIDEO["frames"]
    (x0, y0), (x1, y1) = PATHS[node]
    colour = COLOURS[node] if node < 3 else COLOURS[1 if node % 2 else 2]
    with av.open(str(path), "w") as out:
        stream = out.add_stream("libvpx", rate=VIDEO["fps"])
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        for i in range(frames):
            f = i / (frames - 1)
            x, y = x0 + f * (x1 - x0), y0 + f * (y1 - y0)
            image = Image.new("RGB", (w, h), (30, 34, 40))
            draw = ImageDraw.Draw(image)
            draw.ellipse((x - 8, y - 8, x + 8, y + 8), fill=colour)
            draw.text((4, 2), f"q{query} n{node}", fill=(255, 255, 255))
            frame = av.VideoFrame.from_ndarray(np.asarray(image), format="rgb24")
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)


def video_spec(folder: Path, n_queries: int = 5) -> Path:
    """A spec of ``n_queries`` queries (s = 2) whose every node is a 2 s video."""
    (folder / "clips").mkdir(parents=True)
    rng = np.random.default_rng(3)
    queries = []
    for q in range(n_queries):
        nodes = []
        for n in range(7):
            write_video(folder / "clips" / f"q{q}-n{n}.webm", q, n)
            features = [round(float(v), 3) for v in rng.normal(size=3)]
            nodes.append({"features": features, "video": f"clips/q{q}-n{n}.webm"})
        queries.append({"nodes": nodes})
    w, h = VIDEO["size"]
    spec = {
        "title": "Dots on video",
        "subqueries": 2,
        "features": ["gain", "care", "pace"],
        "text": {"agent": "the dot", "task": "The clips show two ways the dot could move on."},
        "media": {
            "fps": VIDEO["fps"],
            "duration": VIDEO["frames"] / VIDEO["fps"],
            "width": w,
            "height": h,
        },
        "queries": queries,
    }
    path = folder / "spec.yaml"
    path.write_text(yaml.safe_dump(spec, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def worlds_server(browser, tmp_path_factory):  # noqa: ANN001, ANN201
    """A real `rdyn serve` with the studies "nav", "imp" (trajectories) and "vid" (videos)."""
    tmp = tmp_path_factory.mktemp("browser-worlds")
    dbs = {
        "nav": navigation_db(tmp),
        "imp": import_spec(ROOT / "examples" / "imported-task" / "spec.yaml", tmp / "imp.npz"),
        "vid": import_spec(video_spec(tmp / "video-task"), tmp / "vid.npz"),
    }
    studies = {slug: {**STUDY, "query_db": str(db)} for slug, db in dbs.items()}
    with harness.study_server(tmp / "server", studies=studies) as url:
        yield url


# --- the participant --------------------------------------------------------------------------


# How far apart (clip seconds) two media players' clocks may be: each waits alone for a frame
# still loading (static/js/media.js), so they drift apart by that wait (0.3 s seen at 8x).
MEDIA_OFFSET_S = 1.0


def check_sync(page, key: str) -> tuple[int, float]:  # noqa: ANN001
    """Check the step ``key``'s option players against the recorder; return the number of
    samples taken while both played and the largest clock offset between them (s)."""
    rec = page.evaluate("() => window.__rdyn")
    log = [e for e in rec["log"] if e["key"] == key]

    def first(kind: str, side: str) -> int:
        found = [i for i, e in enumerate(log) if e["type"] == kind and e["side"] == side]
        assert found, (kind, side, log)
        return found[0]

    start = {side: log[first("clipstart", side)]["t"] for side in ("left", "right")}
    assert abs(start["left"] - start["right"]) < 20, start  # started together, one clock
    ended = max(first("clipended", side) for side in ("context", "left", "right"))
    unlock = min(first("unlock", label) for label in ("A", "B"))
    assert unlock > ended, log  # the choice unlocked only after both options had ended
    both, offset = 0, 0.0
    for sample in (s["st"] for s in rec["samples"] if s["key"] == key):
        a, b = sample
        media = a["media"] or b["media"]
        if a["playing"] and b["playing"]:
            both += 1
            offset = max(offset, abs(a["now"] - b["now"]))
            assert offset <= (MEDIA_OFFSET_S if media else 0.1 + 1e-9), sample  # one clock
        elif a["max"] == b["max"] and not media:
            assert not (a["ended"] or b["ended"]), sample  # equally long: they end together
    return both, offset


def check_cards(page) -> list[dict]:  # noqa: ANN001
    """Every card's player drew its clip: agents for top-down clips, a served video or frames
    for media clips; every clip shown to its end."""
    cards = page.evaluate(CARDS_JS)
    state = page.evaluate(STATE_JS)
    clips = {"context": state["step"]["context"]}
    left = state["step"]["left"]
    right = "B" if left == "A" else "A"
    clips.update(left=state["step"]["options"][left], right=state["step"]["options"][right])
    assert [c["side"] for c in cards] == ["context", "left", "right"], cards
    for card in cards:
        clip = clips[card["side"]]
        assert not card["unavailable"], card
        assert card["now"] == card["max"] > 0, card  # played to its end
        if clip["format"] == "rdyn-topdown/1":
            assert card["topdown"] and card["egos"] == 1, card
            assert card["agents"] == len(clip["agents"]) >= 2, (card, len(clip["agents"]))
        else:
            assert clip["format"] == "rdyn-media/1", clip["format"]
            if clip["kind"] == "video":
                video = card["video"]
                assert video and MEDIA_URL.match(video["src"]), card
                assert video["time"] >= video["duration"] - 0.15, card  # at its last frame
            else:
                assert card["canvas"] and all(MEDIA_URL.match(u) for u in clip["frames"]), card
    return cards


def take_study(page, url: str, slug: str, artifacts: Path) -> dict:  # noqa: ANN001
    """Take the study ``slug`` as a new participant; checks on the way; some figures back."""
    console: list[str] = []
    page.on("console", lambda m: console.append(m.text) if m.type == "error" else None)
    page.add_init_script(RECORDER_JS)
    p = Participant(page, url, slug=slug)
    p.open()
    p.to_learning()
    answered, both_playing, offset = [], 0, 0.0
    for query_index in range(N_QUERIES):
        for subquery in (1, 2):
            step = p.wait_for_choice("subquery")
            assert (step["query_index"], step["subquery"]) == (query_index, subquery)
            heading = page.locator("section.query h1").inner_text()
            assert heading and not DRIVING_WORDS.search(heading), heading
            key = f"subquery:{query_index}:{subquery}"
            n, off = check_sync(page, key)
            both_playing, offset = both_playing + n, max(offset, off)
            check_cards(page)
            if subquery == 2:
                # The context of sub-query 2 is the clip chosen in sub-query 1.
                assert step["context"] == answered[-1]["chosen"]["clip"]
            if (query_index, subquery) == (0, 1):
                page.screenshot(path=artifacts / f"worlds-{slug}-subquery.png", full_page=True)
            if (query_index, subquery) == (0, 2):
                page.reload()  # mid-query: the same sub-query comes back, played again
                assert p.wait_for_choice("subquery") == step
                n, off = check_sync(page, key)
                both_playing, offset = both_playing + n, max(offset, off)
                check_cards(page)
            answered.append(p.choose("A" if subquery == 1 else "B"))
    rating_heading = page.locator("section.rating h1")
    expect(rating_heading).to_be_visible()
    assert not DRIVING_WORDS.search(rating_heading.inner_text()), rating_heading.inner_text()
    p.rate_all(value=5, screenshot=artifacts / f"worlds-{slug}-rating.png")
    assert p.completion_code().strip()
    assert p.errors == [] and console == [], (p.errors, console)
    print(f"{slug}: {both_playing} samples with both options playing, offset {offset:.1f} s")
    return {"both_playing": both_playing, "offset": offset}


def test_a_navigation_study(worlds_server, new_page, artifacts) -> None:  # noqa: ANN001
    figures = take_study(new_page(), worlds_server, "nav", artifacts)
    assert figures["both_playing"] >= 1  # the clocks were compared at least once mid-play


def test_a_study_on_imported_trajectories(worlds_server, new_page, artifacts) -> None:  # noqa: ANN001
    figures = take_study(new_page(), worlds_server, "imp", artifacts)
    assert figures["both_playing"] >= 1


def test_a_study_on_imported_videos(worlds_server, new_page, artifacts) -> None:  # noqa: ANN001
    page = new_page()  # clips at the harness's 20×: videos play at Chromium's 16 and seek
    media = []
    page.on("response", lambda r: media.append(r) if "/media/" in r.url else None)
    figures = take_study(page, worlds_server, "vid", artifacts)
    assert figures["both_playing"] >= 1
    videos = [r for r in media if r.url.endswith(".webm")]
    assert videos and all(r.status in (200, 206) for r in videos), [
        (r.url, r.status) for r in media
    ]
    ranged = [r for r in videos if r.status == 206]
    assert ranged, [(r.url, r.status) for r in videos]  # the browser asked for byte ranges
    for r in ranged:
        assert r.request.all_headers().get("range", "").startswith("bytes="), r.url
        assert r.headers["content-type"] == "video/webm"
        assert r.headers["content-range"].startswith("bytes ")


def test_a_video_plays_at_the_servers_clip_speed(worlds_server, new_page) -> None:  # noqa: ANN001
    page = new_page()
    p = Participant(page, worlds_server, slug="vid")
    p.open()
    p.agree()
    start = page.get_by_role("button", name="Start the practice question")
    # the example clip (2 s of video, 0.1 s at 20×) ends and unlocks the practice: Chromium
    # refuses playback rates above 16, so media.js plays faster clips at 16 on the clock
    expect(start).to_be_enabled()
    assert p.errors == []
