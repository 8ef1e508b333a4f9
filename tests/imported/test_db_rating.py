"""Rating items from the database (app.worlds.db_rating) on a tiny imported database."""

from __future__ import annotations

import numpy as np

from app.driving.features import FEATURE_NAMES
from app.driving.rating import mode_validation_weights
from app.worlds.base import MEDIA_FORMAT, TOPDOWN_FORMAT
from app.worlds.db_rating import continuations, design, join_clips, plan_from_database
from app.worlds.registry import get_world


def test_continuations_are_the_paths_below_the_demo() -> None:
    assert continuations(1) == [(1,), (2,)]
    assert continuations(2) == [(1, 3), (1, 4), (2, 5), (2, 6)]
    assert len(continuations(3)) == 8


def test_the_best_continuation_is_chosen(imported) -> None:
    db = imported()
    # query 0: option A (node 1) raw (2, 1), option B (node 2) raw (1, 3)
    gain, care = np.array([1.0, 0.0]), np.array([0.0, 1.0])
    for w, node in ((gain, 1), (care, 2)):
        plan = plan_from_database(db, [w, w], np.random.default_rng(1), allowed=np.array([0]))
        assert plan.db_query == 0
        assert plan.plans["w1"].nodes == (node,) and plan.plans["w2"].nodes == (node,)
        assert plan.record["continuations"]["w1"]["labels"] == [["q1A", "q1B"][node - 1]]
        clip = plan.plans["w1"].clip()
        assert clip["format"] == TOPDOWN_FORMAT and clip["t0"] == 0.4  # after the demo
        assert "query" not in clip and "node" not in clip  # rating clips stay opaque
        assert clip["agents"] == db.clip(0, node)["agents"]
    assert plan.record["source"] == "database" and not plan.record["passed"]  # w1 = w2
    assert ["w1", "w2"] in plan.record["duplicates"]


def test_through_the_world_and_image_continuations(imported) -> None:
    db = imported()
    world = get_world("imported")
    w = [np.array([1.0, 0.0]), np.array([0.0, 1.0])]
    plan = world.plan_rating_item(db, w, np.random.default_rng(0), allowed=np.array([1]))
    assert set(plan.weights) == {"w1", "w2", "w1_perturbed", "w2_perturbed", "random"}
    clip = plan.plans["random"].clip()
    assert clip["format"] == MEDIA_FORMAT and clip["kind"] == "images" and clip["t0"] == 0.6


def test_design_perturbs_every_component_of_another_world() -> None:
    hats = [np.array([1.0, -2.0, 0.5]), np.array([0.3, 0.3, -1.0])]
    w = design(hats, np.random.default_rng(4), None, ("a", "b", "c"))
    # the driving design itself holds components 0 and 3 (IndexError for d = 3)
    assert list(w) == ["w1", "w2", "w1_perturbed", "w2_perturbed", "random"]
    for j in (0, 1):
        np.testing.assert_array_equal(w[f"w{j + 1}"], hats[j])
        assert np.all(w[f"w{j + 1}_perturbed"] != hats[j])  # none held
    assert w["random"].shape == (3,)
    driving = [np.arange(1.0, 6.0), -np.arange(1.0, 6.0)]  # driving's names: its design exactly
    same = design(driving, np.random.default_rng(5), [1], FEATURE_NAMES)
    expected = mode_validation_weights(driving, np.random.default_rng(5), modes=[1])
    assert all(np.array_equal(same[n], expected[n]) for n in expected) and list(same) == list(
        expected
    )


def test_join_clips_of_a_path() -> None:
    agent = {"id": "a", "role": "ego", "shape": {"kind": "circle", "radius": 1}}
    parts = [
        {
            "format": TOPDOWN_FORMAT,
            "dt": 0.1,
            "steps": 2,
            "query": 0,
            "node": n,
            "label": "x",
            "agents": [{**agent, "states": [[n, 0, 0], [n + 0.5, 0, 0], [n + 1, 0, 0]]}],
        }
        for n in (1, 3)
    ]
    joined = join_clips(parts)
    assert joined["steps"] == 4 and "node" not in joined
    assert [s[0] for s in joined["agents"][0]["states"]] == [1, 1.5, 2, 3.5, 4]
    video = {"format": MEDIA_FORMAT, "kind": "video", "dt": 0.1, "steps": 10, "fps": 10}
    both = join_clips([{**video, "src": "/m/a"}, {**video, "src": "/m/b", "steps": 5}])
    assert [s["src"] for s in both["segments"]] == ["/m/a", "/m/b"] and both["steps"] == 15


def test_the_world_block_takes_the_spec_words(imported) -> None:
    block = get_world("imported").for_database(imported())
    assert block["title"] == "Tiny task" and block["renderer"] == "topdown"
    assert block["text"]["agent"] == "the bot"  # the spec's
    assert block["text"]["task"] == "The clips show two ways the task could go."  # neutral


def test_a_demo_is_found_when_every_query_was_asked(imported) -> None:
    db = imported()
    w = [np.array([1.0, 0.0]), np.array([0.0, 1.0])]
    plan = plan_from_database(db, w, np.random.default_rng(2), allowed=np.array([], dtype=int))
    assert 0 <= plan.db_query < len(db) and plan.record["demo_reused"] is True
    assert plan.plans["w1"].clip()["format"]


def test_a_spec_may_set_the_servers_words(imported) -> None:
    words = {"rating_prompt": "Good bot.", "public_title": "Bots", "rating_item": "bot"}
    block = get_world("imported").for_database(imported(edit=lambda s: s.update(text=words)))
    assert {k: block["text"][k] for k in words} == words
    default = get_world("imported").for_database(imported())["text"]
    assert default["public_title"] == "Tiny task" and default["rating_prompt"]  # the spec's title


def test_a_database_of_media_only_has_the_media_renderer(imported) -> None:
    """No legend of agents on the page for videos and image sequences (the renderer says it)."""

    def media_only(spec: dict) -> None:
        spec["queries"] = [spec["queries"][1]]  # the image-sequence query alone

    assert get_world("imported").for_database(imported(edit=media_only))["renderer"] == "media"
