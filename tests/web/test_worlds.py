"""A study gets its world from its database (issue 30): the state JSON names it, a world
without attention checks refuses them (422 naming the setting), and the exports name feature
columns by the world's features (a tiny test world, ``tests.worlds.toy``)."""

from __future__ import annotations

import pytest

from app.driving.world import WORLD as DRIVING
from app.web.dryrun.client import ParticipantApi
from app.worlds import registry
from tests.web.helpers import ADMIN, Participant, logged_in
from tests.worlds.toy import FEATURES, save_toy_database
from tests.worlds.toy import WORLD as TOY


def test_the_state_names_the_driving_world(env) -> None:  # noqa: ANN001
    participant = Participant(env.client())
    state = participant.state()
    assert state["world"] == {
        "name": "driving",
        "title": DRIVING.title,
        "renderer": "driving",
        "text": DRIVING.text,
    }
    assert {"phase", "progress", "step"} <= set(state)
    state = participant.ok("consent", {"agree": True})
    assert state["step"]["text"] == DRIVING.text["instructions"] and state["world"]["name"]


@pytest.fixture
def toy_db(tmp_path, monkeypatch):  # noqa: ANN001, ANN201
    monkeypatch.setitem(registry.BUILT_IN, "toy", "tests.worlds.toy")
    return save_toy_database(tmp_path / "toy.npz", n=12)


def test_a_study_on_another_worlds_database(env, toy_db) -> None:  # noqa: ANN001
    client = env.client()
    base = {"query_db": str(toy_db), "n_queries": 3, "n_ratings": 0, "samples": 200}
    body = {"slug": "toy", "name": "Toy", "config": {**base, "attention_checks": 1}}
    response = client.post("/api/v1/admin/studies", json=body, headers=ADMIN)
    assert response.status_code == 422, response.text
    assert "attention_checks" in response.text and "'toy'" in response.text
    body["config"] = {**base, "comprehension_check": "on"}
    response = client.post("/api/v1/admin/studies", json=body, headers=ADMIN)
    assert response.status_code == 422 and "comprehension_check" in response.text
    body["config"] = base
    response = client.post("/api/v1/admin/studies", json=body, headers=ADMIN)
    assert response.status_code == 201, response.text
    config = response.json()["config"]
    assert config["query_db_features"] == len(FEATURES) and config["practice_query"] == 0
    assert config["public_title"] == TOY.title  # not driving's default public title
    assert client.post("/api/v1/admin/studies/toy/open", headers=ADMIN).status_code == 200
    participant = ParticipantApi(client, "toy")
    state = participant.state()
    assert state["world"]["name"] == "toy" and state["world"]["renderer"] == "topdown"
    state = participant.act("consent", {"agree": True})
    assert state["step"]["text"] == TOY.text["instructions"]  # the default text: the world's
    assert state["step"]["example"]["format"] == "rdyn-topdown/1"
    participant.act("advance", {})
    state = participant.act("advance", {"choice": "A", "rt_ms": 900})
    assert state["phase"] == "learning" and state["step"]["kind"] == "subquery"
    # 5 s to answer: watching the toy's 2-s clips (context, then both options), not too fast
    # (against driving's 5-s clips it would be: the "too fast" rule takes the study's clips)
    watched = [{"type": "watched", "clip": c, "ms": 2000} for c in ("context", "A", "B")]
    events = [{"type": "shown", "t_ms": 0, "speed": 1}, {"type": "choose", "t_ms": 5000}]
    for _ in range(3):
        step = state["step"]
        body = {"query_index": step["query_index"], "subquery": step["subquery"],
                "choice": "A", "rt_ms": 5000, "events": events + watched}  # fmt: skip
        state = participant.act("answers", body)
    summary = client.get("/api/v1/admin/studies/toy/export/summary.json", headers=ADMIN)
    assert [row["flags"] for row in summary.json()] == [[]], summary.text
    header = client.get("/api/v1/admin/studies/toy/export/posteriors.csv", headers=ADMIN)
    columns = header.text.splitlines()[0].split(",")
    assert {"mean_w1[progress]", "sd_w2[politeness]", "mean_alpha1[comfort]"} <= set(columns)
    assert not [c for c in columns if "speed" in c or "heading" in c]  # no driving names
    panel = client.get("/api/v1/admin/studies/toy/recruitment", headers=ADMIN).json()
    seconds = 90 + 2 + (3 * 2 + 5) + 3 * (2 * (3 * 2 + 5) + 1)  # the toy's clips: 10 × 0.2 s
    assert panel["time_estimate"]["minutes"] == 3 == -(-seconds // 60)  # 5 s clips: 4
    page = logged_in(env).get("/admin/studies/toy/edit")
    assert (
        page.status_code == 200
        and "World of this database: Toy dots (<code>toy</code>)" in page.text
    )


def test_an_imported_study_speaks_its_specs_words(env, tmp_path) -> None:  # noqa: ANN001
    from tests.imported.conftest import import_tiny

    words = {"agent": "the bot", "rating_prompt": "The bot did well.", "preparing": "one moment"}
    db = import_tiny(tmp_path, edit=lambda spec: spec.update(text=words))
    client = env.client()
    base = {"query_db": str(tmp_path / "db.npz"), "subqueries": 1, "n_ratings": 1, "samples": 200}
    body = {"slug": "tiny", "name": "Tiny", "config": {**base, "n_queries": 2}}
    response = client.post("/api/v1/admin/studies", json=body, headers=ADMIN)
    # 3 queries less the practice (0) and the example (1): refused at creation, not mid-study
    assert response.status_code == 422 and "n_queries" in response.text, response.text
    assert "at most 1 (its 3 queries less the practice and the example query)" in response.text
    body["config"] = {**base, "n_queries": 1}
    created = client.post("/api/v1/admin/studies", json=body, headers=ADMIN)
    assert created.status_code == 201 and created.json()["config"]["public_title"] == "Tiny task"
    update = {"config": {"n_queries": 3}}
    response = client.patch("/api/v1/admin/studies/tiny", json=update, headers=ADMIN)
    assert response.status_code == 422 and "at most 1" in response.text, response.text
    assert client.post("/api/v1/admin/studies/tiny/open", headers=ADMIN).status_code == 200
    participant = ParticipantApi(client, "tiny")
    state = participant.state()
    assert state["world"]["title"] == "Tiny task" == db.title  # the spec's, not the world's
    assert state["world"]["text"]["agent"] == "the bot"
    state = participant.act("consent", {"agree": True})
    assert state["step"]["text"] == registry.get_world("imported").text["instructions"]
    participant.act("advance", {})
    state = participant.act("advance", {"choice": "A", "rt_ms": 900})
    step = state["step"]
    answer = {"query_index": 0, "subquery": 1, "choice": "A", "rt_ms": 900, "replays": 0}
    assert step["kind"] == "subquery" and step["query_index"] == 0
    participant.act("answers", answer)
    state = participant.state()  # polls while the item is prepared
    assert state["phase"] == "rating" and state["step"]["prompt"] == "The bot did well."
