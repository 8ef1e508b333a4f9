"""Admin API: authentication of every route, study creation/validation/versioning, status."""

from __future__ import annotations

import pytest
from fastapi.routing import APIRoute

from app.study.models import Participant as ParticipantRow
from app.study.models import Study
from app.web import api
from app.web.admin.api import OLD_PATHS
from tests.web.helpers import ADMIN, SLUG, Participant

PUBLIC = {(m, r.path) for r in api.router.routes for m in r.methods}


def api_routes(routes: list) -> list[APIRoute]:
    """Every APIRoute, descending into included routers (FastAPI keeps them nested)."""
    out = []
    for route in routes:
        nested = getattr(route, "original_router", None)
        out += api_routes(nested.routes) if nested is not None else [route]
    return out


def admin_routes(app) -> list[tuple[str, str]]:  # noqa: ANN001
    """Every /api route of the app that is not part of the participant API."""
    found = []
    for route in api_routes(app.routes):
        if isinstance(route, APIRoute) and route.path.startswith("/api/"):
            found += [(m, route.path) for m in route.methods if (m, route.path) not in PUBLIC]
    return sorted(found)


def concrete(path: str) -> str:
    return (
        path.replace("{slug}", SLUG)
        .replace("{filename}", "participants.csv")
        .replace("{participant_id}", "x")
        .replace("{job_id}", "x")
    )


def test_admin_routes_are_found(env) -> None:  # noqa: ANN001
    routes = admin_routes(env.app)
    assert ("POST", "/api/v1/admin/studies") in routes and (
        "DELETE",
        "/api/v1/admin/participants/{participant_id}",
    ) in routes
    assert len(routes) >= 12


@pytest.mark.parametrize("credential", ["missing", "wrong", "participant"])
def test_every_admin_route_refuses_without_the_admin_token(env, credential: str) -> None:  # noqa: ANN001
    client = env.client()
    headers = {
        "missing": {},
        "wrong": {"Authorization": "Bearer not-the-token"},
        "participant": Participant(env.client()).headers,
    }[credential]
    before = env.counts()
    for method, path in admin_routes(env.app):
        env.app.state.login_limiter.succeeded("testclient")  # the limit: test_security.py
        response = client.request(method, concrete(path), headers=headers, json={})
        expected = 401 if credential == "missing" else 403
        assert response.status_code == expected, (method, path, response.text)
    assert env.counts() == before


def test_public_listing_is_off_by_default(env) -> None:  # noqa: ANN001
    listed = env.client().get("/api/v1/studies")  # issue 12: RDYN_PUBLIC_INDEX, off by default
    assert listed.status_code == 404 and "study link" in listed.json()["detail"]
    one = env.client().get(f"/api/v1/studies/{SLUG}").json()  # by public title, never the name
    assert one == {"slug": SLUG, "title": "How people judge driving"}


def new_study(env, query_db_path, slug: str = "s2", **config: object):  # noqa: ANN001, ANN201
    body = {"slug": slug, "name": "Second", "config": {"query_db": str(query_db_path), **config}}
    return env.client().post("/api/v1/admin/studies", json=body, headers=ADMIN)


def test_create_list_get_open_pause_close(env, query_db_path) -> None:  # noqa: ANN001
    conditions = [
        {"name": "active", "acquisition": "information"},
        {"name": "random", "acquisition": "random", "n_queries": 1},
    ]
    created = new_study(
        env, query_db_path, conditions=conditions, transition_prior=[[0.9, 0.1], [0.2, 0.8]]
    )
    assert created.status_code == 201, created.text
    out = created.json()
    assert out["status"] == "draft" and not out["is_open"] and out["config_version"] == 1
    assert out["config"]["conditions"][1] == {
        "name": "random",
        "acquisition": "random",
        "n_queries": 1,
    }
    assert out["config"]["query_db_checksum"]
    client = env.client()
    assert client.get("/api/v1/studies/s2").status_code == 404  # a draft is not public
    listed = client.get("/api/v1/admin/studies", headers=ADMIN).json()
    assert [s["slug"] for s in listed] == [SLUG, "s2"]
    assert listed[0]["counts"]["real"]["total"] == 0
    assert client.post("/api/v1/admin/studies/s2/pause", headers=ADMIN).status_code == 409
    assert client.post("/api/v1/admin/studies/s2/open", headers=ADMIN).json()["status"] == "open"
    assert client.get("/api/v1/studies/s2").status_code == 200
    assert client.post("/api/v1/admin/studies/s2/pause", headers=ADMIN).json()["is_open"] is False
    assert client.post("/api/v1/admin/studies/s2/close", headers=ADMIN).json()["status"] == "closed"
    assert client.post("/api/v1/admin/studies/s2/open", headers=ADMIN).status_code == 409
    detail = client.get("/api/v1/admin/studies/s2", headers=ADMIN).json()
    assert detail["status"] == "closed"
    assert new_study(env, query_db_path).status_code == 409  # the slug exists


BAD_CONFIGS = [
    ({"modes": 0}, "modes"),
    ({"subqueries": 3}, "s = 3 but the query database has s = 2"),
    ({"samples": 201}, "multiple of 4"),
    ({"transition_prior": [[0.5, 0.6], [0.5, 0.5]]}, "row-stochastic"),
    ({"transition_prior": [[1.0]]}, "2x2"),
    ({"transition_prior": "diagonal"}, "transition_prior"),
    ({"acquisition": "greedy"}, "acquisition"),
    ({"n_queries": 0}, "n_queries"),
    ({"rating_modes": 3}, "rating_modes"),
    ({"query_db": "/no/such.npz"}, "no query database"),
    ({"conditions": [{"name": "a"}, {"name": "a"}]}, "unique"),
    ({"conditions": [{"name": "a", "samples": 10}]}, "condition 'a'"),
    ({"conditions": [{"name": "a", "modes": 3}]}, "modes"),
    ({"redirect_url": "javascript:alert(1)"}, "redirect_url"),
    ({"prior_from": {"study": "test", "min_queries": 50}}, "no participant answered"),
    ({"practice_query": 100000}, "practice_query"),
    ({"no_such_key": 1}, "no_such_key"),
    ({"screen_particles": -1}, "screen_particles"),
    ({"screen_candidates": 0}, "screen_candidates"),
]


@pytest.mark.parametrize(("config", "message"), BAD_CONFIGS)
def test_bad_configurations_are_422_and_change_nothing(env, query_db_path, config, message) -> None:  # noqa: ANN001
    before = env.counts()
    response = new_study(env, query_db_path, **config)
    assert response.status_code == 422, response.text
    assert message in response.json()["detail"]
    assert env.counts() == before
    patched = env.client().patch(
        f"/api/v1/admin/studies/{SLUG}", json={"config": config}, headers=ADMIN
    )
    if config.get("query_db") is None:
        assert patched.status_code == 422, patched.text
    assert env.count(Study) == before["studies"]


def test_bad_slug_is_422(env, query_db_path) -> None:  # noqa: ANN001
    assert new_study(env, query_db_path, slug="Bad Slug!").status_code == 422


def test_edit_is_versioned_and_locked_once_a_participant_started(env) -> None:  # noqa: ANN001
    client = env.client()
    waiting = Participant(env.client())  # joined, not consented: does not lock the study
    patched = client.patch(
        f"/api/v1/admin/studies/{SLUG}",
        json={"name": "Renamed", "config": {"n_queries": 3}},
        headers=ADMIN,
    )
    assert patched.status_code == 200, patched.text
    assert patched.json()["config_version"] == 2 and patched.json()["config"]["n_queries"] == 3
    assert patched.json()["config"]["samples"] == 200  # other keys kept
    waiting.ok("consent", {"agree": True})
    late = client.patch(
        f"/api/v1/admin/studies/{SLUG}", json={"config": {"n_queries": 4}}, headers=ADMIN
    )
    assert late.status_code == 409
    renamed = client.patch(f"/api/v1/admin/studies/{SLUG}", json={"name": "Again"}, headers=ADMIN)
    assert renamed.status_code == 200 and renamed.json()["config_version"] == 2
    with env.engine.connect() as conn:
        versions = conn.execute(ParticipantRow.__table__.select()).mappings().all()
    assert [v["config_version"] for v in versions] == [2]


def test_simulated_flag_needs_the_admin_token(env) -> None:  # noqa: ANN001
    client = env.client()
    url = f"/api/v1/studies/{SLUG}/participants"
    assert client.post(url, json={"simulated": True}).status_code == 401
    assert client.post(url, json={}, headers={"X-Rdyn-Simulated": "1"}).status_code == 401
    assert env.count(ParticipantRow) == 0
    ok = client.post(url, json={"simulated": True}, headers=ADMIN)
    assert ok.status_code == 201
    with env.engine.connect() as conn:
        assert conn.execute(ParticipantRow.__table__.select()).mappings().one()["simulated"] is True


def test_write_responses_carry_the_counts(env, query_db_path) -> None:  # noqa: ANN001
    """Issue 11: create, PATCH, open, pause and close returned ``"counts": null``."""
    client = env.client()
    Participant(env.client())
    body = {"slug": "c", "name": "C", "config": {"query_db": str(query_db_path)}}
    responses = [client.post("/api/v1/admin/studies", json=body, headers=ADMIN)]
    responses.append(client.patch("/api/v1/admin/studies/c", json={"name": "C2"}, headers=ADMIN))
    for action in ("open", "pause", "close"):
        responses.append(client.post(f"/api/v1/admin/studies/{SLUG}/{action}", headers=ADMIN))
    for response in responses:
        assert response.status_code in (200, 201), response.text
        counts = response.json()["counts"]
        assert set(counts) == {"real", "simulated", "pilot"}, response.text
    assert responses[0].json()["counts"]["real"]["total"] == 0
    assert responses[-1].json()["counts"]["real"]["total"] == 1


def test_redirect_url_schemes_are_case_insensitive(env, query_db_path) -> None:  # noqa: ANN001
    client = env.client()
    for i, url in enumerate(["HTTPS://app.prolific.com/x?cc={code}", "Http://example.org/"]):
        config = {"query_db": str(query_db_path), "redirect_url": url}
        body = {"slug": f"r{i}", "name": "R", "config": config}
        response = client.post("/api/v1/admin/studies", json=body, headers=ADMIN)
        assert response.status_code == 201, response.text
    for url in ["https://", "ftp://example.org/", "HTTPS:/example.org"]:
        config = {"query_db": str(query_db_path), "redirect_url": url}
        body = {"slug": "bad", "name": "R", "config": config}
        response = client.post("/api/v1/admin/studies", json=body, headers=ADMIN)
        assert response.status_code == 422, (url, response.text)


# --- the old paths (issue 28): aliases of the documented /api/v1/admin routes ---------------

CREDENTIALS = {"missing": {}, "wrong": {"Authorization": "Bearer not-the-token"}, "admin": ADMIN}
PREFIXES = ("/api/v1/admin", "/api/v1")  # the documented one, the old one


def test_the_old_paths_are_routes_hidden_from_the_schema(env) -> None:  # noqa: ANN001
    routes = admin_routes(env.app)
    schema = env.client().get("/openapi.json").json()["paths"]
    for method, path in OLD_PATHS:
        assert (method, f"/api/v1{path}") in routes and (method, f"/api/v1/admin{path}") in routes
        assert method.lower() in schema[f"/api/v1/admin{path}"]
        assert method.lower() not in schema.get(f"/api/v1{path}", {}), path


def answers(env, prefix: str, calls: list, headers: dict) -> list:  # noqa: ANN001
    """(status, body) of each ``(method, path, json)`` call at ``prefix``."""
    out, client = [], env.client()
    for method, path, body in calls:
        env.app.state.login_limiter.succeeded("testclient")  # wrong tokens: no 429 here
        response = client.request(method, prefix + path, json=body, headers=headers)
        text = response.json() if "json" in response.headers.get("content-type", "") else None
        if isinstance(text, dict) and "config" in text:
            text["config"].pop("pilot_key")  # a new random key per study
        out.append((method, response.status_code, text or response.text))
    return out


@pytest.mark.parametrize("credential", CREDENTIALS)
def test_reads_answer_the_same_at_both_prefixes(env, credential: str) -> None:  # noqa: ANN001
    participant = Participant(env.client())
    participant.to_learning()
    pid = participant.id
    calls = [
        ("GET", f"/studies/{SLUG}/export/participants.csv", None),
        ("GET", f"/studies/{SLUG}/export/subqueries.json", None),
        ("GET", f"/studies/{SLUG}/export/nope.xml", None),
        ("GET", f"/participants/{pid}/posterior", None),
        ("GET", f"/participants/{pid}/posterior?iteration=0", None),
        ("GET", "/participants/nobody/posterior", None),
        ("POST", f"/studies/{SLUG}/dry-run", {"n": 0}),
        ("GET", "/dry-runs/nope", None),
        ("PATCH", "/studies/nope", {"name": "x"}),
        ("POST", "/studies/nope/open", None),
        ("DELETE", "/participants/nobody", None),
    ]
    headers = CREDENTIALS[credential]
    documented, old = (answers(env, prefix, calls, headers) for prefix in PREFIXES)
    assert documented == old
    expected = {"missing": {401}, "wrong": {403}, "admin": {200, 404, 422}}[credential]
    assert {status for _, status, _ in documented} <= expected
    assert len({status for _, status, _ in documented}) == len(expected)


@pytest.mark.parametrize("credential", CREDENTIALS)
def test_writes_answer_the_same_at_both_prefixes(make_env, query_db_path, credential: str) -> None:  # noqa: ANN001
    body = {"slug": "s2", "name": "Second", "config": {"query_db": str(query_db_path)}}
    results, counts = [], []
    for prefix in PREFIXES:
        env = make_env()
        pid = Participant(env.client()).id
        calls = [
            ("POST", "/studies", body),
            ("PATCH", "/studies/s2", {"name": "Renamed", "config": {"n_queries": 3}}),
            *(("POST", f"/studies/s2/{action}", None) for action in ("open", "pause", "close")),
            ("POST", f"/studies/{SLUG}/close", None),
            ("DELETE", f"/participants/{pid}", None),
        ]
        results.append(answers(env, prefix, calls, CREDENTIALS[credential]))
        counts.append(env.counts())
    assert results[0] == results[1] and counts[0] == counts[1]
    statuses = [status for _, status, _ in results[0]]
    assert statuses == {"missing": [401] * 7, "wrong": [403] * 7}.get(
        credential, [201, 200, 200, 200, 200, 200, 200]
    )
