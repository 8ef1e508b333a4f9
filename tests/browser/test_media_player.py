"""RDYN.MediaPlayer (static/js/media.js) in real headless Chromium, on a real server: a WebM
video and a PNG sequence of a tiny imported database, served by /media under the app's CSP.
Chromium comes from tests/browser/conftest.py (one Playwright per test run: a second one in
the same thread fails; no Chromium: a skip, under CI=true a failure)."""

from __future__ import annotations

import shutil
import threading
import time
from pathlib import Path

import pytest
import uvicorn

from app.study import migrate
from app.study.db import make_engine, make_sessionmaker, transaction
from app.study.models import Study
from app.web.app import create_app
from app.web.settings import Settings
from app.worlds.db_rating import join_clips
from tests.browser import harness
from tests.imported.conftest import import_tiny

ROOT = Path(__file__).resolve().parents[2]
PAGE = """<!doctype html><html><head><meta charset="utf-8"><title>media</title>
<script src="/static/js/playback.js"></script>
<script src="/static/js/media.js"></script></head>
<body><div id="a"></div><div id="b"></div></body></html>"""
# Runs in the page: two players on one clock; what the events and the media showed.
PLAY = """async ([clipA, clipB]) => {
  const log = [];
  const players = [["a", clipA], ["b", clipB]].map(([id, clip]) => {
    const box = document.getElementById(id);
    for (const kind of ["clipstart", "clipended", "clipstopped"])
      box.addEventListener(kind, () => log.push([id, kind, performance.now()]));
    return new RDYN.MediaPlayer(box, clip, { speed: 1, title: id });
  });
  const videos = [...document.querySelectorAll("video")];
  while (videos.some((v) => v.readyState < 2)) await new Promise((r) => setTimeout(r, 20));
  const mid = new Promise((resolve) => setTimeout(() => resolve(
    videos.map((v) => v.currentTime)), 300));
  const ended = await RDYN.playInSync(players);
  const canvas = document.querySelector("#b canvas");
  const pixel = canvas ? [...canvas.getContext("2d").getImageData(8, 6, 1, 1).data] : null;
  const video = document.querySelector("#a video");
  return { ended, log, mid: await mid, watched: players.map((p) => p.watched),
           plays: players.map((p) => p.plays), pixel,
           videoTime: video ? video.currentTime : null, videoError: video && video.error };
}"""
# A new player shows its first frame before it plays (the images arrive after it is built).
FIRST = """async (clip) => {
  const box = document.getElementById("b");
  new RDYN.MediaPlayer(box, clip, {});
  const canvas = box.querySelector("canvas");
  const red = () => canvas.getContext("2d").getImageData(8, 6, 1, 1).data[0];
  const t0 = performance.now();
  while (red() === 0 && performance.now() - t0 < 10000) await new Promise((r) => setTimeout(r, 20));
  return [...canvas.getContext("2d").getImageData(8, 6, 1, 1).data];
}"""
STOP = """async (clip) => {
  const box = document.getElementById("a");
  const events = [];
  box.addEventListener("clipstopped", () => events.push("stopped"));
  const player = new RDYN.MediaPlayer(box, clip, { speed: 0.5 });
  const done = player.play();
  setTimeout(() => player.stop(), 100);
  const ended = await done;
  player.destroy();
  return { ended, events, watched: player.watched, left: box.children.length };
}"""


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory):  # noqa: ANN201
    """(base URL, database): the app serving a tiny imported database's media and a test page."""
    tmp_path = tmp_path_factory.mktemp("media-player")
    db = import_tiny(tmp_path, video=True)
    url = f"sqlite:///{tmp_path / 'study.sqlite3'}"
    migrate.upgrade(url)
    engine = make_engine(url)
    config = {"query_db": str(tmp_path / "db.npz"), "query_db_checksum": db.checksum}
    with transaction(make_sessionmaker(engine)) as session:
        session.add(Study(slug="media", name="Media", status="open", config=config))
    engine.dispose()
    static = tmp_path / "static"
    (static / "js").mkdir(parents=True)
    for name in ("playback.js", "media.js"):
        shutil.copy(ROOT / "static" / "js" / name, static / "js" / name)
    (static / "page.html").write_text(PAGE)
    settings = Settings(environment="test", secret_key="not-a-placeholder", database_url=url,
                        static_dir=str(static))  # fmt: skip
    port = harness.free_port()
    config = uvicorn.Config(create_app(settings), port=port, lifespan="off", log_level="warning")
    uv = uvicorn.Server(config)
    thread = threading.Thread(target=uv.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not uv.started:
        assert time.monotonic() < deadline and thread.is_alive(), "server did not start"
        time.sleep(0.02)
    yield f"http://127.0.0.1:{port}", db
    uv.should_exit = True
    thread.join(timeout=10)


@pytest.fixture
def page(server, browser):  # noqa: ANN201
    """(page, problems): the test page; problems collects page problems and failed requests
    (but the favicon's)."""
    base, _ = server
    page = browser.new_page()
    problems: list[str] = []
    page.on("pageerror", lambda e: problems.append(str(e)))
    page.on(
        "response",
        lambda r: (
            problems.append(f"{r.status} {r.url}")
            if r.status >= 400 and not r.url.endswith("/favicon.ico")
            else None
        ),
    )
    page.goto(f"{base}/static/page.html")
    yield page, problems
    page.close()


def test_video_and_images_play_to_the_end_together(server, page) -> None:
    _, db = server
    page, problems = page
    video, images = db.clip(2, 0), db.clip(1, 0)  # 0.6 s each: 6 frames at 10 fps, 3 at 5 fps
    out = page.evaluate(PLAY, [video, images])
    assert out["ended"] == [True, True] and out["watched"] == [True, True]
    assert out["plays"] == [1, 1] and out["videoError"] is None, out
    kinds = {(box, kind) for box, kind, _ in out["log"]}
    assert kinds == {("a", "clipstart"), ("a", "clipended"), ("b", "clipstart"), ("b", "clipended")}
    at = {(box, kind): t for box, kind, t in out["log"]}
    assert abs(at["a", "clipstart"] - at["b", "clipstart"]) < 50  # one clock
    assert at["a", "clipended"] - at["a", "clipstart"] >= 600 * 0.99  # not before its time
    assert out["mid"][0] > 0.1  # the video itself played (not only the clock)
    assert out["pixel"][:3] == [50, 20, 0]  # the last PNG frame (red 50, green 10 · 2)
    assert not problems, problems


def test_two_videos_in_sync_and_stop(server, page) -> None:
    _, db = server
    page, problems = page
    clip = db.clip(2, 0)
    out = page.evaluate(PLAY, [clip, {**clip}])
    assert out["ended"] == [True, True]
    a, b = out["mid"]
    assert a > 0.1 and abs(a - b) < 0.2, out["mid"]  # both playing, together
    page.reload()
    assert page.evaluate(FIRST, db.clip(1, 1))[:3] == [120, 0, 0]  # frame 0 of n1, unplayed
    page.reload()
    stopped = page.evaluate(STOP, clip)
    assert stopped == {"ended": False, "events": ["stopped"], "watched": False, "left": 0}
    assert not problems, problems


SEGMENTS = """async (clip) => {
  const box = document.getElementById("a");
  const player = new RDYN.MediaPlayer(box, clip, {});
  const videos = [...box.querySelectorAll("video")];
  while (videos.some((v) => v.readyState < 2)) await new Promise((r) => setTimeout(r, 20));
  const seen = [];
  const watch = setInterval(() => seen.push(videos.map((v) => v.style.display)), 50);
  const t0 = performance.now();
  const ended = await player.play();
  clearInterval(watch);
  return { ended, ms: performance.now() - t0, videos: videos.length,
           shown: [...new Set(seen.map((s) => s.join()))] };
}"""


def test_segments_play_one_after_another(server, page) -> None:
    _, db = server
    page, problems = page
    clip = join_clips([db.clip(2, 0), db.clip(2, 0)])  # a rating continuation of two videos
    out = page.evaluate(SEGMENTS, clip)
    assert out["ended"] is True and out["videos"] == 2 and out["ms"] >= 1200 * 0.99
    assert out["shown"][0] == "block,none" and out["shown"][-1] == "none,block", out
    assert not problems, problems
