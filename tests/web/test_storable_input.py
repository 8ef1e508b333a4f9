"""Issue 32 item 6: one answer to one input on every backend. A NUL character, a lone
surrogate or a non-finite number anywhere in a request body is a 422 naming its field, with
nothing stored, on SQLite and PostgreSQL alike (this suite runs on both: ``.ci/run`` sets
``RDYN_TEST_DATABASE_URL`` for its second pass); anything else is stored exactly."""

from __future__ import annotations

import json
import math

import pytest
from fastapi.routing import APIRoute
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel
from sqlalchemy import select

from app.study.db import make_sessionmaker
from app.study.models import Participant as ParticipantRow
from app.study.models import Study
from app.web import storable
from app.web.storable import KEY, NON_FINITE, NUL, SURROGATE
from tests.web.helpers import ADMIN, SLUG, Participant, answering
from tests.web.test_admin_api import api_routes
from tests.web.test_preview_pilot import csrf_of, logged_in

JOIN = f"/api/v1/studies/{SLUG}/participants"
ADMIN_API = "/api/v1/admin"
NASTY = {"nul": ("a\x00b", NUL), "surrogate": ("a\ud800b", SURROGATE)}
NUMBERS = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf}


def send(client, method: str, path: str, body: object, headers: dict | None = None):  # noqa: ANN001, ANN201
    """``body`` as raw JSON, as a client other than a browser may send it: ``NaN`` and
    ``Infinity`` literals, ``\\u0000`` and ``\\ud800`` escapes (httpx would refuse them)."""
    raw = json.dumps(body)  # ensure_ascii: every unstorable character as an escape
    headers = {"content-type": "application/json", **(headers or {})}
    return client.request(method, path, content=raw.encode(), headers=headers)


def stored(env) -> dict:  # noqa: ANN001
    """Every table's row count, and each study's and participant's stored values."""
    with make_sessionmaker(env.engine)() as session:
        studies = [
            (s.slug, s.name, s.status, s.config_version, s.config)
            for s in session.scalars(select(Study).order_by(Study.slug))
        ]
        people = [
            (p.id, p.phase, p.external_id, p.params)
            for p in session.scalars(select(ParticipantRow).order_by(ParticipantRow.id))
        ]
    return {"counts": env.counts(), "studies": studies, "participants": people}


def assert_refused(response, where: str, message: str) -> None:  # noqa: ANN001
    """A 422 whose detail and only error name ``where`` (a field's path in the body)."""
    assert response.status_code == 422, response.text
    body = response.json()
    assert body["detail"] == f"invalid request: {where}: {message}", body
    assert body["errors"] == [{"field": where, "label": where, "message": message}], body


def study_body(query_db_path, **config: object) -> dict:  # noqa: ANN001
    return {"slug": "two", "name": "Two", "config": {"query_db": str(query_db_path), **config}}


@pytest.mark.parametrize("kind", NASTY)
def test_a_join_with_an_unstorable_text_is_422_naming_the_field(env, kind: str) -> None:  # noqa: ANN001
    text, message = NASTY[kind]
    client = env.client()
    before = stored(env)
    cases = {
        "external_id": {"external_id": text},
        "params.PROLIFIC_STUDY": {"params": {"PROLIFIC_STUDY": text}},
        "pilot_key": {"pilot_key": text},
    }
    for where, body in cases.items():
        assert_refused(send(client, "POST", JOIN, body), where, message)
    key = send(client, "POST", JOIN, {"params": {text: "x"}})
    assert_refused(key, f"params.{storable.printable(text)}", KEY + message)
    assert "\x00" not in key.json()["detail"]  # the key shown escaped
    assert stored(env) == before


@pytest.mark.parametrize("number", NUMBERS)
def test_a_join_with_a_non_finite_parameter_is_422(env, number: str) -> None:  # noqa: ANN001
    before = stored(env)
    body = {"external_id": "p1", "params": {"score": NUMBERS[number]}}
    assert_refused(send(env.client(), "POST", JOIN, body), "params.score", NON_FINITE)
    overflow = env.client().post(
        JOIN, content=b'{"params": {"score": 1e400}}', headers={"content-type": "application/json"}
    )  # Python's json reads 1e400 as infinity
    assert_refused(overflow, "params.score", NON_FINITE)
    assert stored(env) == before


def test_nested_values_in_participant_actions_are_checked(env) -> None:  # noqa: ANN001
    participant = answering(env, "pid-1")
    step = participant.state()["step"]
    answer = {"query_index": step["query_index"], "subquery": step["subquery"], "choice": "A"}
    answer["rt_ms"] = 900
    before = stored(env)
    cases = [
        ("answers", {**answer, "events": [{"t": math.nan}]}, "events.0.t", NON_FINITE),
        ("answers", {**answer, "events": [{"type": "pl\x00y"}]}, "events.0.type", NUL),
        ("answers", {**answer, "events": [[1, [2, math.inf]]]}, "events.0.1.1", NON_FINITE),
        (
            "ratings",
            {"item_index": 0, "ratings": {"c\ud800": 4}, "rt_ms": 900},
            "ratings.c\\ud800",
            KEY + SURROGATE,
        ),
        ("comprehension", {"attempt": 0, "answers": {"q1": "o\x00"}}, "answers.q1", NUL),
        ("checks", {"check_index": 0, "choice": "A", "rt_ms": math.nan}, "rt_ms", NON_FINITE),
        ("advance", {"choice": "A", "events": ["\ud800"]}, "events.0", SURROGATE),
    ]
    for path, body, where, message in cases:
        url = f"/api/v1/participant/{path}"
        assert_refused(
            send(participant.client, "POST", url, body, participant.headers), where, message
        )
    assert stored(env) == before
    participant.answer_current()  # the refusals left the participant where they were


@pytest.mark.parametrize("kind", NASTY)
def test_admin_writes_with_an_unstorable_text_are_422(env, query_db_path, kind: str) -> None:  # noqa: ANN001
    text, message = NASTY[kind]
    client = env.client()
    participant = Participant(env.client(), "pid-2")
    before = stored(env)
    cases = [
        ("POST", "/studies", {**study_body(query_db_path), "name": text}, "name"),
        ("POST", "/studies", study_body(query_db_path, consent_text=text), "consent_text"),
        ("POST", "/studies", study_body(query_db_path, completion_code=text), "completion_code"),
        ("POST", "/studies", {**study_body(query_db_path), "slug": text}, "slug"),
        (
            "POST",
            "/studies",
            study_body(query_db_path, conditions=[{"name": text}]),
            "conditions",
        ),
        ("PATCH", f"/studies/{SLUG}", {"name": text}, "name"),
        ("PATCH", f"/studies/{SLUG}", {"config": {"public_title": text}}, "public_title"),
        ("PATCH", f"/studies/{SLUG}", {"config": {"query_db": text}}, "query_db"),
        ("POST", f"/studies/{SLUG}/clone", {"slug": "copy", "name": text}, "name"),
        (
            "POST",
            f"/studies/{SLUG}/exclusions",
            {"participant_id": participant.id, "reason": text},
            "reason",
        ),
    ]
    for method, path, body, field in cases:
        response = send(client, method, f"{ADMIN_API}{path}", body, ADMIN)
        assert response.status_code == 422, (path, field, response.text)
        errors = response.json()["errors"]
        assert [e["field"] for e in errors] == [field], response.text
        assert errors[0]["message"].endswith(message), response.text
    assert stored(env) == before


def test_a_non_finite_transition_matrix_is_422(env, query_db_path) -> None:  # noqa: ANN001
    before = stored(env)
    G = [[math.nan, 0.5], [0.5, 0.5]]
    response = send(
        env.client(),
        "POST",
        f"{ADMIN_API}/studies",
        study_body(query_db_path, transition_prior=G),
        ADMIN,
    )
    errors = response.json()["errors"]
    assert response.status_code == 422 and errors[0]["field"] == "transition_prior", errors
    assert errors[0]["message"] == NON_FINITE
    assert stored(env) == before


def test_the_dashboard_forms_refuse_a_nul_the_same_way(env) -> None:  # noqa: ANN001
    client = logged_in(env)
    before = stored(env)
    token = csrf_of(client, "/admin/studies/new")
    form = {"csrf_token": token, "slug": "nul", "name": "N\x00", "query_db": "x"}
    created = client.post("/admin/studies", data=form, follow_redirects=False)
    assert created.status_code == 422 and NUL in created.text, created.text
    token = csrf_of(client, f"/admin/studies/{SLUG}/edit")
    edited = client.post(
        f"/admin/studies/{SLUG}/edit",
        data={"csrf_token": token, "name": "Test", "consent_text": "x\x00"},
        follow_redirects=False,
    )
    assert edited.status_code == 422 and f"consent_text: {NUL}" in edited.text, edited.text
    cloned = client.post(
        f"/admin/studies/{SLUG}/clone",
        data={"csrf_token": token, "new_slug": "copy", "name": "C\x00"},
        follow_redirects=False,
    )
    assert cloned.status_code == 422 and f"name: {NUL}" in cloned.text, cloned.text
    assert stored(env) == before


def test_a_nul_in_a_path_or_query_parameter_is_422_on_every_backend(env) -> None:  # noqa: ANN001
    """Looked up, not stored: PostgreSQL refused the lookup (422) where SQLite found nothing."""
    client = env.client()
    before = stored(env)
    cases = {
        "/api/v1/studies/te%00st": "path.slug",
        f"{ADMIN_API}/participants/x%00/posterior": "path.participant_id",
        f"{ADMIN_API}/studies/{SLUG}/export/participants.csv?simulated=%00": "query.simulated",
    }
    for url, where in cases.items():
        assert_refused(client.get(url, headers=ADMIN), where, NUL)
    page = client.get(f"/s/{SLUG}?PROLIFIC_PID=a%00b")
    assert page.status_code == 422 and f"query.PROLIFIC_PID: {NUL}" in page.text, page.text
    assert client.get(f"/s/{SLUG}?PROLIFIC_PID=ab").status_code == 200
    assert stored(env) == before


def test_the_walk_is_in_document_order_and_takes_any_depth() -> None:
    deep: list = ["\x00"]
    for _ in range(5_000):  # deeper than Python's recursion limit (1 000)
        deep = [deep]
    assert list(storable.problems(deep)) == [((0,) * 5_000 + (0,), NUL)]
    body = {"a": [1.5, math.inf], "b\x00": {"c": "\ud800"}, "d": "fine"}
    assert list(storable.problems(body)) == [
        (("a", 1), NON_FINITE),
        (("b\\u0000",), KEY + NUL),
        (("b\\u0000", "c"), SURROGATE),
    ]


# The dashboard's forms that FastAPI parses (its generated ``Body_...`` models): the clone
# form calls ``check_form`` (as ``forms.read_form`` does for the study form); the others store
# no text of theirs (a token compared, a status or a dry-run size checked against a list).
FORM_ROUTES = {
    "login",
    "logout",
    "set_status",
    "start_dry_run",
    "clone_form",
    "delete_participant",
}


def test_every_request_body_is_a_storable_model(env) -> None:  # noqa: ANN001
    """A new body model that skips the rule would store what PostgreSQL refuses again."""
    bodies, forms = set(), set()
    for route in api_routes(env.app.routes):
        if isinstance(route, APIRoute) and route.body_field is not None:
            annotation = route.body_field.field_info.annotation
            kinds = getattr(annotation, "__args__", (annotation,))
            models = {k for k in kinds if isinstance(k, type) and issubclass(k, BaseModel)}
            if any(m.__name__.startswith("Body_") for m in models):
                forms.add(route.name)
            else:
                bodies |= models
    assert len(bodies) >= 10, bodies
    assert all(issubclass(b, storable.StorableModel) for b in bodies), bodies
    assert forms == FORM_ROUTES


# --- the property: refused exactly when unstorable, else stored exactly -----------------------

ANY_CHARACTER = st.characters(codec=None, exclude_categories=())  # NUL and surrogates too
TEXTS = st.text(ANY_CHARACTER, max_size=30) | st.sampled_from(["\x00", "\ud800", "\udfff"])
NUMBERS_ANY = st.floats() | st.sampled_from(list(NUMBERS.values()))
PROPERTY = settings(
    max_examples=60,
    deadline=None,
    database=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


def expected_errors(text: str, number: float) -> list[tuple[str, str]]:
    """The (field, message) of each refused value of the property's join, in body order."""
    problem = NUL if "\x00" in text else SURROGATE
    bad = "\x00" in text or any(0xD800 <= ord(c) <= 0xDFFF for c in text)
    key = f"params.k{storable.printable(text)}"
    found = [("external_id", problem), ("params.source", problem), (key, KEY + problem)]
    found = found if bad else []
    return found + ([(key, NON_FINITE)] if not math.isfinite(number) else [])


def _rows_with(env, external_id: str) -> list[ParticipantRow]:  # noqa: ANN001
    with make_sessionmaker(env.engine)() as session:
        stmt = select(ParticipantRow).where(ParticipantRow.external_id == external_id)
        return list(session.scalars(stmt))


@PROPERTY
@given(text=TEXTS, number=NUMBERS_ANY)
def test_any_join_is_refused_exactly_when_unstorable_else_stored_exactly(env, text, number) -> None:  # noqa: ANN001, E501
    before = env.counts()
    external_id = f"p{text}"
    params = {"source": text, f"k{text}": number}
    response = send(env.client(), "POST", JOIN, {"external_id": external_id, "params": params})
    refused = expected_errors(text, number)
    if refused:
        assert response.status_code == 422, response.text
        assert [(e["field"], e["message"]) for e in response.json()["errors"]] == refused
        assert env.counts() == before
        return
    assert response.status_code in (200, 201), response.text
    expected = external_id.strip()
    rows = _rows_with(env, expected)
    assert len(rows) == 1, rows
    if response.status_code == 201:  # a first join stores the parameters as sent
        assert rows[0].params == params
        assert json.dumps(rows[0].params) == json.dumps(params)  # -0.0 and every last bit
