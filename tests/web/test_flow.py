"""A whole participant from the study link to the completion code, and the pages."""

from __future__ import annotations

from sqlalchemy import select

from app.study import models
from app.study.config import StudyConfig
from app.study.session import recruitment
from tests.web.helpers import Participant

PROLIFIC = {"PROLIFIC_PID": "pid-1", "STUDY_ID": "st-9", "SESSION_ID": "se-3"}


def rows(env, model, **where):
    from app.study.db import make_sessionmaker

    with make_sessionmaker(env.engine)() as session:
        stmt = select(model).filter_by(**where)
        return list(session.scalars(stmt))


def test_whole_participant_from_link_to_completion_code(make_env):
    env = make_env(redirect_url="https://example.org/done?cc={code}", completion_code="C0DE42")
    client = env.client()
    p = Participant(client, "pid-1", **PROLIFIC)
    assert p.join.status_code == 201
    assert client.cookies.get("rdyn_p_test") == p.join.json()["token"]

    state = p.state()
    assert state["phase"] == "consent" and state["step"]["kind"] == "consent"
    assert state["step"]["title"] and state["step"]["text"]
    state = p.ok("consent", {"agree": True})
    assert state["phase"] == "instructions"
    assert state["step"]["example"]["format"] == "rdyn-clip/1"
    state = p.ok("advance", {})
    assert state["phase"] == "practice" and state["step"]["left"] in "AB"
    assert set(state["step"]["options"]) == {"A", "B"}
    state = p.ok("advance", {"choice": "B", "rt_ms": 700})
    assert state["phase"] == "learning"
    assert state["progress"] == {"done": 0, "total": 2}

    seen = []
    for q in range(2):
        for i in (1, 2):
            step = state["step"]
            assert (step["kind"], step["query_index"], step["subquery"]) == ("subquery", q, i)
            assert step["left"] in ("A", "B")
            a, b = step["options"]["A"], step["options"]["B"]
            db_query, node = map(int, a["id"].split(":"))
            assert b["id"] == f"{db_query}:{node + 1}" and node % 2 == 1
            assert len(a["features"]["scaled"]) == 5
            if i == 2:  # the context is the option chosen in sub-query 1 (A)
                assert step["context"]["id"] == seen[-1]["options"]["A"]["id"]
            seen.append(step)
            state = p.answer_current("A")
        if q == 0:
            assert state["progress"] == {"done": 1, "total": 2}

    # the request that ends learning returns at once: the item is planned in the background
    assert state["phase"] == "rating" and state["progress"] == {"done": 0, "total": 1}
    assert state["step"]["kind"] in ("preparing", "rating")
    state = p.state()  # read again (as the page does) until it is there
    assert state["progress"] == {"done": 0, "total": 1}
    step = state["step"]
    assert step["kind"] == "rating" and step["item_index"] == 0
    assert step["prompt"] == "I would like to ride this car." and step["scale"] == {
        "min": 1,
        "max": 7,
    }
    assert len(step["clips"]) == 5 and len({c["id"] for c in step["clips"]}) == 5
    assert all("variant" not in c and ":" not in c["id"] for c in step["clips"])
    state = p.rate_current(6)

    assert state["phase"] == "done"
    assert state["step"] == {
        "kind": "done",
        "completion_code": "C0DE42",
        "redirect_url": "https://example.org/done?cc=C0DE42",
        "instruction": recruitment.DONE_INSTRUCTIONS[("prolific", True)],  # came from Prolific
    }
    (row,) = rows(env, models.Participant, id=p.id)
    assert row.params == PROLIFIC and row.external_id == "pid-1"
    assert row.user_agent and row.finished_at is not None and row.consented_at is not None
    assert len(rows(env, models.ShownSubquery, participant_id=p.id)) == 4
    assert all(
        r.rt_ms == 1500 and r.replays == 1 and r.events for r in rows(env, models.ShownSubquery)
    )
    assert len(rows(env, models.QuerySelection, participant_id=p.id)) == 2
    snapshots = rows(env, models.PosteriorSnapshot, participant_id=p.id)
    assert [s.iteration for s in snapshots] == [0, 1, 2]
    (practice,) = rows(env, models.PracticeAnswer, participant_id=p.id)
    assert practice.choice == "B" and practice.rt_ms == 700
    (item,) = rows(env, models.RatingItem, participant_id=p.id)
    variants = sorted(v["variant"] for v in item.variants.values())
    assert variants == ["random", "w1", "w1_perturbed", "w2", "w2_perturbed"]
    ratings = rows(env, models.Rating, item_id=item.id)
    assert sorted(r.variant for r in ratings) == variants and {r.value for r in ratings} == {6}


def test_done_without_ratings_or_redirect_gives_a_participant_code(make_env):
    env = make_env(n_queries=1, n_ratings=0)
    p = Participant(env.client())
    p.to_learning()
    p.answer_current("B")
    state = p.answer_current("A")
    assert state["phase"] == "done"
    assert len(state["step"]["completion_code"]) == 8 and state["step"]["redirect_url"] is None


def test_declining_consent_ends_politely_and_stores_nothing_more(env):
    p = Participant(env.client(), "pid-x", PROLIFIC_PID="pid-x")
    state = p.ok("consent", {"agree": False})
    assert state["phase"] == "declined" and state["step"]["kind"] == "declined"
    assert state["step"]["text"]
    before = env.counts()
    assert p.post("advance", {}).status_code == 409
    assert p.post("consent", {"agree": True}).status_code == 409
    body = {"query_index": 0, "subquery": 1, "choice": "A", "rt_ms": 1}
    assert p.post("answers", body).status_code == 409
    assert p.ok("consent", {"agree": False})["phase"] == "declined"
    assert p.state()["phase"] == "declined"
    assert env.counts() == before
    assert env.counts()["shown_subqueries"] == 0 and env.counts()["posterior_snapshots"] == 0


def test_pages_render_the_study_and_unknown_slugs_are_404(env):
    client = env.client()
    index = client.get("/")
    assert index.status_code == 200 and "/s/test" not in index.text  # no public index: issue 12
    page = client.get("/s/test?PROLIFIC_PID=abc")
    assert page.status_code == 200
    assert 'data-study-slug="test"' in page.text and 'data-api="/api/v1"' in page.text
    assert "data-clip-speed" in page.text
    missing = client.get("/s/nope")
    assert missing.status_code == 404 and "nope" in missing.text
    api_missing = client.post("/api/v1/studies/nope/participants", json={})
    assert api_missing.status_code == 404 and api_missing.json()["detail"]
    assert client.get("/api/v1/studies").status_code == 404  # test_recruitment.py: the index on


def test_study_config_round_trips_unknown_keys():
    config = StudyConfig.from_json({"n_queries": 3, "future_key": 1})
    assert config.n_queries == 3 and config.extra == {"future_key": 1}


def test_healthz_says_ok_when_the_database_answers(env) -> None:  # noqa: ANN001
    response = env.client().get("/healthz")
    assert response.status_code == 200
    assert response.json() == {"status": "ok"}


def test_the_practice_trial_stores_its_events_and_refuses_oversized_ones(env) -> None:  # noqa: ANN001
    p = Participant(env.client(), "practice-events")
    p.ok("consent", {"agree": True})
    p.ok("advance", {})
    huge = [{"type": "blur", "t_ms": i, "pad": "x" * 40} for i in range(2000)]
    before = env.counts()
    refused = p.post("advance", {"choice": "A", "rt_ms": 900, "events": huge})
    assert refused.status_code == 422 and "events" in refused.text
    assert env.counts() == before and p.state()["phase"] == "practice"
    events = [{"type": "blur", "t_ms": 120}, {"type": "focus", "t_ms": 480}]
    assert p.ok("advance", {"choice": "B", "rt_ms": 900, "events": events})["phase"] == "learning"
    (row,) = rows(env, models.PracticeAnswer, participant_id=p.id)
    assert (row.choice, row.rt_ms, row.events) == ("B", 900, events)
