"""The attention check shows an unmistakable drift and says what is drawn (issue 27, item 4)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from app.study.session import checks
from tests.web.helpers import Participant

CSS = Path(__file__).resolve().parents[2] / "static" / "css" / "app.css"


def footprint(clip: dict) -> tuple[np.ndarray, np.ndarray]:
    """(|x| of the body's outer side, |x| of its inner side) per step, from the clip JSON as
    clip.js draws it (a car length × width rectangle turned by θ)."""
    ego = np.array(clip["ego"])
    length, width = clip["car"]["length"], clip["car"]["width"]
    half = 0.5 * length * np.abs(np.cos(ego[:, 2])) + 0.5 * width * np.abs(np.sin(ego[:, 2]))
    return np.abs(ego[:, 0]) + half, np.abs(ego[:, 0]) - half


def lines_of(clip: dict) -> tuple[float, float]:
    """|x| of the solid white outer lane line and of the red dashed road edge (clip.js)."""
    road = clip["road"]
    white = max(road["lane_centres"]) + road["lane_width"] / 2
    return white, max(road["edges"])


def test_the_check_drift_puts_over_half_the_car_on_the_shoulder_for_a_second(make_env) -> None:  # noqa: ANN001
    env = make_env(attention_checks=1, n_queries=2)
    p = Participant(env.client(), "pid-drift")
    p.to_learning()
    p.answer_current("A")
    step = p.answer_current("A")["step"]
    assert step["kind"] == "check"
    drifting = [o for o, c in step["options"].items() if c["manoeuvre"] == "drift_shoulder"]
    (expected,) = drifting
    other = "B" if expected == "A" else "A"
    white, red = lines_of(step["options"][expected])
    outer, inner = footprint(step["options"][expected])
    share = np.clip(outer - white, 0, None) / (outer - inner)
    dt = step["options"][expected]["dt"]
    assert (share > 0.5).sum() * dt >= 1.0  # over half the car past the white line for ≥ 1 s
    assert outer.max() <= red + 1e-6  # never over the red dashed road edge onto the grass
    assert not step["options"][expected]["collision"]["any"]
    keep_outer, _ = footprint(step["options"][other])
    assert keep_outer.max() <= white - checks.MIN_INSIDE + 1e-6  # the other stays in its lane
    # the question and the note name what is drawn
    assert step["question"] == checks.ROAD_QUESTION and step["note"] == checks.ROAD_NOTE
    for words in (
        "solid white line",
        "light grey",
        "shoulder",
        "red dashed line",
        "more than half",
    ):
        assert words in step["note"], words
    assert "red-and-white" not in step["note"] and "leaves the road" not in step["question"]


def rule(selector: str) -> str:
    match = re.search(re.escape(selector) + r"\s*\{([^}]*)\}", CSS.read_text())
    assert match, selector
    return match.group(1)


def test_the_named_lines_and_colours_are_the_ones_drawn() -> None:
    """The note's solid white line is the outer lane line, its red dashed line the road edge,
    its light grey shoulder lighter than the dark grey road (static/css/app.css)."""
    lane_edge, road_edge = rule(".clip-svg .lane-edge"), rule(".clip-svg .road-edge")
    assert "#f4f4f4" in lane_edge and "dasharray" not in lane_edge  # solid white
    assert "#c0392b" in road_edge and "stroke-dasharray" in road_edge  # red dashed
    css = CSS.read_text()

    def lightness(name: str) -> int:
        value = re.search(rf"--{name}:\s*#([0-9a-f]{{6}})", css).group(1)
        return sum(int(value[i : i + 2], 16) for i in (0, 2, 4))

    assert lightness("shoulder") > lightness("asphalt") + 150  # light grey against dark grey
