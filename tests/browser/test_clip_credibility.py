"""Every clip a participant is shown is a car driving on a road (issue 10, "Done when").

A participant takes the whole study in Chromium; every clip JSON the page received and drew
(the instructions' example, the practice, each sub-query's context and options, the rating
item's demo and its planned continuations) is checked: the ego car is on the road in every
frame (on the asphalt unless the segment is a labelled drift onto the shoulder), its heading
stays within 45° of the road direction, and it never overlaps the other car.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from app.driving.quality import segment_quality
from tests.browser.participant import Participant

pytestmark = pytest.mark.timeout(600)  # a hang catcher, generous for a busy machine
API = "/api/v1/participant/"
NEXT_STEP_JS = """() => document.querySelector('.completion-code')
  || document.querySelector('section.query:not([data-stale])')
  || document.querySelector('section.rating:not([data-stale])')"""
SHOWN_IDS_JS = "() => [...document.querySelectorAll('[data-clip-id]')].map(e => e.dataset.clipId)"


def clips_of(step: dict) -> list[dict]:
    """Every clip of a step as the participant API sends it."""
    out = []
    for key in ("example", "context", "demo"):
        if isinstance(step.get(key), dict):
            out.append(step[key])
    out += list((step.get("options") or {}).values())
    out += list(step.get("clips") or [])
    return out


def check_clip(clip: dict) -> list[str]:
    """What is wrong with one clip (empty: a car driving on a road, clear of the other)."""
    ego, env = np.asarray(clip["ego"], float), np.asarray(clip["env"], float)
    q = segment_quality(ego, env)
    where = f"clip {clip.get('id')} ({clip.get('label', 'rating')}, {clip.get('manoeuvre')})"
    problems = []
    if not q["on_road"]:
        problems.append(f"{where} leaves the road")
    # A database segment stays on the asphalt unless it is a labelled drift onto the shoulder;
    # a planned rating clip may use the shoulder (a learned reward can like the road edge,
    # the road_boundary feature), never beyond the road's edges.
    planned = "manoeuvre" not in clip
    if not planned and not q["on_asphalt"] and clip["manoeuvre"] != "drift_shoulder":
        problems.append(f"{where} leaves the asphalt without being a labelled drift")
    if q["max_heading"] > math.radians(45):
        problems.append(f"{where} turns {math.degrees(q['max_heading']):.0f} degrees")
    if q["collision"] or clip["collision"]["any"]:
        problems.append(f"{where} overlaps the other car")
    return problems


def test_every_clip_a_participant_sees_is_a_car_driving_on_a_road(new_page, base_url):
    page = new_page()
    received: dict[str, dict] = {}

    def record(response) -> None:  # noqa: ANN001
        if API in response.url and response.status == 200:
            step = json.loads(response.text()).get("step") or {}
            for clip in clips_of(step):
                received[clip["id"]] = clip

    page.on("response", record)
    p = Participant(page, base_url)
    p.open()
    p.agree()
    shown: set[str] = set(page.evaluate(SHOWN_IDS_JS))
    p.read_instructions()
    while True:
        page.wait_for_function(NEXT_STEP_JS, timeout=120_000)  # a rating item may be planned
        shown |= set(page.evaluate(SHOWN_IDS_JS))
        if page.locator(".completion-code").count():
            break
        if page.locator("section.rating").count():
            p.rate_all(5)
        else:
            p.choose("A")
    assert p.completion_code()
    assert not p.errors, p.errors
    shown.discard("")
    assert shown, "no clip was drawn"
    assert shown <= set(received), f"clips drawn but not received: {shown - set(received)}"
    kinds = {received[c].get("label", "rating") for c in shown}
    assert {"q0", "q1A", "q1B", "q2A|A"} & kinds and "rating" in kinds, kinds
    problems = [msg for clip_id in sorted(shown) for msg in check_clip(received[clip_id])]
    assert problems == []
