"""One definition of completed — finished and not excluded — behind the study page, the target
line, the studies list, the analysis and the exports, with the finished-but-excluded count
beside it; a manual exclusion says that it reopens a recruitment place (issue 27, item 7)."""

from __future__ import annotations

import csv
import io

import pytest

from tests.web.helpers import ADMIN, SLUG, Participant, logged_in

BASE = f"/api/v1/admin/studies/{SLUG}"


def complete(p: Participant) -> None:
    """Take a joined participant through the study (N = 2, no rating items)."""
    state = p.to_learning()
    while state["phase"] == "learning":
        state = p.answer_current("A")
    assert state["phase"] == "done", state


def exclude(env, p: Participant) -> dict:  # noqa: ANN001
    body = {"participant_id": p.id, "reason": "talked on the phone"}
    response = env.client().post(f"{BASE}/exclusions", json=body, headers=ADMIN)
    assert response.status_code == 201, response.text
    return response.json()


@pytest.fixture
def two_finished_one_excluded(make_env):  # noqa: ANN001, ANN201
    """Target size 3, two real participants finished, the second excluded by hand."""
    env = make_env(n_ratings=0, target_size=3)
    kept, dropped = Participant(env.client(), "P-kept"), Participant(env.client(), "P-dropped")
    complete(kept)
    complete(dropped)
    return env, kept, dropped, exclude(env, dropped)


def test_a_manual_exclusion_says_it_reopens_a_recruitment_place(
    two_finished_one_excluded,  # noqa: ANN001
) -> None:
    env, _, _, result = two_finished_one_excluded
    effect = result["recruitment"]
    assert effect["reopens_place"] is True
    assert (effect["completed_before"], effect["completed"], effect["target_size"]) == (2, 1, 3)
    assert "reopens a recruitment place" in effect["message"]
    assert "P-dropped" in effect["message"] and "1 / 3 completed" in effect["message"]
    recruitment = env.client().get(f"{BASE}/recruitment", headers=ADMIN).json()
    assert recruitment["admission"]["completed"] == 1


def test_an_exclusion_that_holds_no_place_says_so(make_env) -> None:  # noqa: ANN001
    env = make_env(n_ratings=0, target_size=3)
    idle = Participant(env.client(), "P-idle")  # joined, never consented: holds a place
    effect = exclude(env, idle)["recruitment"]
    assert effect["reopens_place"] is True  # active in the last 30 min: it held a place
    unlimited = make_env(n_ratings=0)  # no target size, no quota
    with_no_target = Participant(unlimited.client(), "P-free")
    complete(with_no_target)
    body = {"participant_id": with_no_target.id, "reason": "test"}
    response = unlimited.client().post(f"{BASE}/exclusions", json=body, headers=ADMIN)
    effect = response.json()["recruitment"]
    assert effect["reopens_place"] is False and "no place reopens" in effect["message"]


def test_every_count_of_completed_agrees_after_an_exclusion(two_finished_one_excluded) -> None:  # noqa: ANN001
    env, kept, dropped, _ = two_finished_one_excluded
    admin = logged_in(env)
    board = admin.get(f"/admin/studies/{SLUG}.json").json()
    assert board["real"]["counts"]["completed"] == 1
    assert board["real"]["counts"]["completed_excluded"] == 1
    assert [c["completed"] for c in board["conditions"]] == [1]
    page = admin.get(f"/admin/studies/{SLUG}").text
    assert '<dd data-count="completed">1</dd>' in page
    assert ">(1 excluded)</dd>" in page
    assert '<strong id="target-completed" title="finished and not excluded">1</strong>' in page
    assert "> (1 excluded)</span> / 3 target" in page
    target = board["target"]
    assert (target["completed"], target["completed_excluded"], target["target_size"]) == (1, 1, 3)
    listed = env.client().get("/api/v1/admin/studies", headers=ADMIN).json()
    (study,) = [s for s in listed if s["slug"] == SLUG]
    assert study["counts"]["real"]["completed"] == 1
    assert study["counts"]["real"]["completed_excluded"] == 1
    analysis = admin.get(f"/admin/studies/{SLUG}/analysis.json").json()
    assert (analysis["n_completed"], analysis["n_completed_excluded"]) == (1, 1)
    assert [c["n_completed"] for c in analysis["by_condition"]] == [1]
    # with the excluded ones included, the excluded participant is still not completed
    everyone = admin.get(f"/admin/studies/{SLUG}/analysis.json", params={"excluded": "true"})
    assert [c["n_completed"] for c in everyone.json()["by_condition"]] == [1]
    assert "1 completed (1 excluded)" in admin.get(f"/admin/studies/{SLUG}/analysis").text
    response = env.client().get(
        f"/api/v1/admin/studies/{SLUG}/export/participants.csv",
        params={"excluded": "true"},
        headers=ADMIN,
    )
    rows = {r["participant_id"]: r for r in csv.DictReader(io.StringIO(response.text))}
    assert rows[kept.id]["completed"] == "True" and rows[dropped.id]["completed"] == "False"
    assert rows[dropped.id]["state"] == "completed" and rows[dropped.id]["excluded"] == "True"
    summary = env.client().get(f"{BASE}/export/summary.json", headers=ADMIN).json()
    assert [(r["participant_id"], r["completed"]) for r in summary] == [(kept.id, True)]
