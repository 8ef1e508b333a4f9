"""The exports' checks (issue 27, item 10): ``checks_passed`` / ``checks_failed`` count checks,
not questions × attempts; posterior columns and the codebook name the features; and a table of
the checks shown (CSV, JSON and in the Psych-DS package), documented in the codebook."""

from __future__ import annotations

import csv
import io
import json
import zipfile

from sqlalchemy import select

from app.driving.features import FEATURE_NAMES
from app.study.db import make_sessionmaker
from app.study.models import CheckAnswer
from app.study.research import exports, psychds
from app.study.session import checks
from app.study.session.flow import screen_label
from tests.web.helpers import ADMIN, SLUG, Participant

RIGHT = {q.id: q.correct for q in checks.COMPREHENSION}
ONE_WRONG = {**RIGHT, "choose": "fastest"}


def fetch(env, name: str, **params: str):  # noqa: ANN001, ANN201
    url = f"/api/v1/admin/studies/{SLUG}/export/{name}"
    response = env.client().get(url, params=params, headers=ADMIN)
    assert response.status_code == 200, response.text
    if name.endswith(".csv"):
        return list(csv.DictReader(io.StringIO(response.text)))
    if name.endswith(".zip"):
        return zipfile.ZipFile(io.BytesIO(response.content))
    return json.loads(response.text)


def comprehension(p: Participant, number: int, answers: dict) -> dict:
    return p.ok("comprehension", {"attempt": number, "answers": answers, "rt_ms": 3000})


def answer_check(env, p: Participant, right: bool) -> dict:  # noqa: ANN001
    step = p.state()["step"]
    assert step["kind"] == "check", step
    with make_sessionmaker(env.engine)() as session:
        expected = session.scalars(
            select(CheckAnswer.expected).where(
                CheckAnswer.participant_id == p.id,
                CheckAnswer.kind == "attention",
                CheckAnswer.check_index == step["check_index"],
            )
        ).one()
    choice = expected if right else ("B" if expected == "A" else "A")
    p.ok("checks", {"check_index": step["check_index"], "choice": choice, "rt_ms": 1100})
    return {"left": step["left"], "expected": expected, "choice": choice}


def retried_comprehension_and_a_check(env) -> tuple[Participant, dict]:  # noqa: ANN001
    """A participant who got a comprehension question wrong, then all of them right, then
    answered the attention check right."""
    p = Participant(env.client(), "P-checks")
    p.ok("consent", {"agree": True})
    assert comprehension(p, 0, ONE_WRONG)["phase"] == "instructions"  # a retry
    assert comprehension(p, 1, RIGHT)["phase"] == "practice"
    p.ok("advance", {"choice": "A", "rt_ms": 800})
    p.answer_current("A")
    p.answer_current("B")
    return p, answer_check(env, p, right=True)


def test_checks_passed_and_failed_count_checks_not_questions_times_attempts(make_env) -> None:  # noqa: ANN001
    env = make_env(attention_checks=1, comprehension_check="on")
    p, _ = retried_comprehension_and_a_check(env)
    (row,) = fetch(env, "summary.json")
    assert row["participant_id"] == p.id
    # 6 comprehension answers (3 questions × 2 attempts, 1 wrong) and 1 attention check: the
    # comprehension check passed at its second attempt and the attention check passed
    assert (row["checks_passed"], row["checks_failed"]) == (2, 0)
    assert row["comprehension_attempts"] == 2


def test_a_comprehension_check_failed_in_every_attempt_counts_once(make_env) -> None:  # noqa: ANN001
    env = make_env(comprehension_check="on", comprehension_fail="flag")
    p = Participant(env.client(), "P-flagged")
    p.ok("consent", {"agree": True})
    comprehension(p, 0, ONE_WRONG)
    assert comprehension(p, 1, ONE_WRONG)["phase"] == "practice"  # flagged, goes on
    (row,) = fetch(env, "summary.json", excluded="true")
    assert (row["checks_passed"], row["checks_failed"]) == (0, 1)
    # one attempt made with a retry open: neither passed nor failed yet
    q = Participant(env.client(), "P-retrying")
    q.ok("consent", {"agree": True})
    comprehension(q, 0, ONE_WRONG)
    rows = {r["participant_id"]: r for r in fetch(env, "summary.json", excluded="true")}
    assert (rows[q.id]["checks_passed"], rows[q.id]["checks_failed"]) == (0, 0)
    assert rows[q.id]["comprehension_attempts"] == 1


def test_posterior_columns_and_the_codebook_name_the_features(env) -> None:  # noqa: ANN001
    p = Participant(env.client(), "P-names")
    p.to_learning()
    (row,) = fetch(env, "summary.json")
    assert row["participant_id"] == p.id
    for f in FEATURE_NAMES:
        assert f"mean_w1[{f}]" in row and f"sd_alpha1[{f}]" in row
    assert not any(c.endswith("[0]") for c in row)
    (posterior,) = fetch(env, "posteriors.json")
    assert "mean_w2[speed]" in posterior
    codebook = fetch(env, "psychds.zip").read("codebook.md").decode()
    assert (
        "| `mean_w1[speed]` | posterior mean of reward weight w1 of feature speed (modes in the "
        "reported naming, see naming_certainty) |" in codebook
    )
    assert "feature 0" not in codebook


def test_parameter_names_keep_the_index_without_usable_feature_names() -> None:
    names = ["w1[0]", "w1[1]", "alpha1[1]", "b1"]
    assert exports.named_parameters(names, ["a", "b"]) == ["w1[a]", "w1[b]", "alpha1[b]", "b1"]
    assert exports.named_parameters(names, ["a", "a"]) == names  # repeated
    assert exports.named_parameters(names, ["", "b"]) == names  # missing
    assert exports.named_parameters(names, ["x[1]", "b"]) == names  # brackets


def test_the_checks_table_has_one_row_per_check_shown(make_env) -> None:  # noqa: ANN001
    env = make_env(attention_checks=1, comprehension_check="on")
    p, check = retried_comprehension_and_a_check(env)
    rows = fetch(env, "checks.json")
    assert {r["participant_id"] for r in rows} == {p.id}
    attention = [r for r in rows if r["check_kind"] == "attention"]
    comprehension_rows = [r for r in rows if r["check_kind"] == "comprehension"]
    assert len(comprehension_rows) == 2 * len(checks.COMPREHENSION)
    assert [
        (r["attempt"], r["question"], r["answer"], r["correct"]) for r in comprehension_rows
    ] == [
        (a, q.id, answers[q.id], answers[q.id] == q.correct)
        for a, answers in enumerate((ONE_WRONG, RIGHT))
        for q in checks.COMPREHENSION
    ]
    (a,) = attention
    assert a["check_index"] == 0 and a["attempt"] == 0 and a["after_query"] == 1
    assert a["question"] == checks.ROAD_QUESTION and a["left"] == check["left"]
    assert (a["expected"], a["answer"], a["correct"]) == (check["expected"], check["choice"], True)
    assert a["expected_on_screen"] == screen_label(check["expected"], check["left"])
    assert a["answer_on_screen"] == screen_label(check["choice"], check["left"])
    assert a["rt_ms"] == 1100 and a["shown_at"].endswith("+00:00")
    assert a["answered_at"].endswith("+00:00")
    table = fetch(env, "checks.csv")
    assert [r["check_kind"] for r in table] == [r["check_kind"] for r in rows]
    (shown,) = [r for r in table if r["check_kind"] == "attention"]
    assert shown["answer_on_screen"] == a["answer_on_screen"] and shown["correct"] == "True"
    package = fetch(env, "psychds.zip")
    name = psychds.data_file_name(SLUG, "checks")
    text = package.read(name).decode("utf-8")
    assert list(csv.DictReader(io.StringIO(text))) == table
    description = json.loads(package.read("dataset_description.json"))
    documented = {v["name"]: v["description"] for v in description["variableMeasured"]}
    for column in exports.CHECK_COLUMNS:
        assert "undocumented" not in documented[column], column
    assert f"## {name}" in package.read("codebook.md").decode()
