"""The tidy one-row-per-participant summary export and the per-trial events export (issue 12,
items 6 and 7): final posterior means and sds equal the stored snapshot's, ratings per variant,
checks, flags and the exclusion; CSV and JSON agree; every timestamp carries its zone."""

from __future__ import annotations

import csv
import io
import json

import pytest
from sqlalchemy import select

from app.driving.features import FEATURE_NAMES
from app.study.cohort import Cohort
from app.study.config import config_of
from app.study.db import make_sessionmaker
from app.study.learning import snapshots
from app.study.models import CheckAnswer, Exclusion, PosteriorSnapshot, Rating, RatingItem, Study
from app.study.models import Participant as ParticipantRow
from app.study.research import exports
from tests.web.helpers import ADMIN, SLUG, answering


@pytest.fixture
def study(env):  # noqa: ANN001, ANN201
    """One participant who finished (two checks, a flag), one half-way who is excluded."""
    done = answering(env, "P-done", "ABBA", rating=6, PROLIFIC_PID="P-done")
    half = answering(env, "P-half", "B")
    with make_sessionmaker(env.engine)() as session:
        row = session.get(ParticipantRow, done.id)
        row.flags = [{"flag": "same_side", "detail": "always left", "at": "2026-12-17T00:00:00Z"}]
        for i, passed in enumerate((True, False)):
            session.add(
                CheckAnswer(
                    participant_id=done.id,
                    kind="attention",
                    check_index=i,
                    expected="A",
                    answer="A" if passed else "B",
                    passed=passed,
                    events=[{"type": "focus", "t_ms": 10, "visible": True}],
                )
            )
        study_id = session.scalars(select(Study.id).where(Study.slug == SLUG)).one()
        session.add(
            Exclusion(study_id=study_id, participant_id=half.id, rule="manual", reason="test run")
        )
        session.commit()
    return {"done": done, "half": half}


def fetch(env, name: str, **params: str):  # noqa: ANN001, ANN201
    response = env.client().get(
        f"/api/v1/admin/studies/{SLUG}/export/{name}", params=params, headers=ADMIN
    )
    assert response.status_code == 200, response.text
    if name.endswith(".csv"):
        return list(csv.DictReader(io.StringIO(response.text)))
    return json.loads(response.text)


def test_the_summary_has_one_row_per_participant_with_the_final_posterior(env, study) -> None:  # noqa: ANN001
    rows = fetch(env, "summary.json")
    assert [r["participant_id"] for r in rows] == [study["done"].id]  # the excluded one is out
    [row] = rows
    with make_sessionmaker(env.engine)() as session:
        config = config_of(session.scalars(select(Study).where(Study.slug == SLUG)).one())
        names = exports.named_parameters(config.model_spec().parameter_names(), FEATURE_NAMES)
        snap = session.scalars(
            select(PosteriorSnapshot).where(
                PosteriorSnapshot.participant_id == study["done"].id,
                PosteriorSnapshot.iteration == config.n_queries,
            )
        ).one()
        named = snapshots.named(snap, config.model_spec())  # the modes in the reported naming
        ratings = session.execute(
            select(Rating.variant, Rating.value)
            .join(RatingItem)
            .where(RatingItem.participant_id == study["done"].id)
        ).all()
    assert row["posterior_iteration"] == config.n_queries
    assert [row[f"mean_{n}"] for n in names] == pytest.approx(named.mean().tolist())
    assert [row[f"sd_{n}"] for n in names] == pytest.approx(named.sd().tolist())
    assert row["naming_certainty"] == named.certainty
    assert "mean_w1[road_boundary]" in row and "sd_alpha1[heading]" in row
    for variant, value in ratings:
        assert row[f"rating_mean_{variant}"] == value == 6
    assert {"rating_mean_w1", "rating_mean_w2_perturbed", "rating_mean_random"} <= set(row)
    assert row["kind"] == "real" and row["excluded"] is False and row["exclusion_rule"] is None
    assert row["queries_answered"] == 2 and row["phase"] == "done"
    assert row["checks_passed"] == 1 and row["checks_failed"] == 1
    assert row["flags"] == ["same_side"]
    assert row["started_at"].endswith("+00:00") and row["finished_at"].endswith("+00:00")
    assert row["total_seconds"] > 0


def test_excluded_rows_and_csv_agree_with_json(env, study) -> None:  # noqa: ANN001
    rows = fetch(env, "summary.json", excluded="true")
    by_id = {r["participant_id"]: r for r in rows}
    half = by_id[study["half"].id]
    assert half["excluded"] is True and half["exclusion_rule"] == "manual"
    assert half["exclusion_reason"] == "test run" and half["finished_at"] is None
    assert half["total_seconds"] is None and half["posterior_iteration"] == 0  # the prior
    table = fetch(env, "summary.csv", excluded="true")
    assert [r["participant_id"] for r in table] == [r["participant_id"] for r in rows]
    for text_row, json_row in zip(table, rows, strict=True):
        assert float(text_row["mean_w1[speed]"]) == pytest.approx(json_row["mean_w1[speed]"])
        assert text_row["flags"] == json.dumps(json_row["flags"])
        assert text_row["started_at"] == json_row["started_at"]
    # the long-format exports carry the zone too (SQLite returns naive datetimes)
    for name in ("participants.json", "subqueries.json", "ratings.json", "posteriors.json"):
        for r in fetch(env, name, excluded="true"):
            for key, value in r.items():
                if key.endswith("_at") and value:
                    assert value.endswith("+00:00"), (name, key, value)


def test_the_events_log_has_one_row_per_event(env, study) -> None:  # noqa: ANN001
    events = fetch(env, "events.json")
    answers = [e for e in events if e["trial_kind"] == "subquery"]
    assert len(answers) == 2 * 4  # the helper sends play and ended with each of 4 answers
    assert [e["event_type"] for e in answers[:2]] == ["play", "ended"]
    assert [e["t_ms"] for e in answers[:2]] == [0, 5000]
    assert {(e["trial_index"], e["subquery"]) for e in answers} == {
        (0, 1), (0, 2), (1, 1), (1, 2),
    }  # fmt: skip
    checks = [e for e in events if e["trial_kind"] == "attention"]
    assert len(checks) == 2 and json.loads(checks[0]["extra"]) == {"visible": True}
    assert all(e["participant_id"] == study["done"].id for e in events)
    table = fetch(env, "events.csv")
    assert len(table) == len(events) and table[0]["event_type"] == "play"


def test_an_event_row_takes_t_ms_or_t_and_keeps_the_rest_as_json() -> None:
    row = exports.event_row("rating", 2, None, 5, {"type": "blur", "t": 1200, "hidden": True})
    assert row == {
        "trial_kind": "rating",
        "trial_index": 2,
        "subquery": None,
        "event_index": 5,
        "event_type": "blur",
        "t_ms": 1200,
        "extra": '{"hidden": true}',
    }
    both = exports.event_row("subquery", 0, 1, 0, {"type": "play", "t_ms": 7, "t": 9})
    assert both["t_ms"] == 7 and json.loads(both["extra"]) == {"t": 9}
    odd = exports.event_row("subquery", 0, 1, 1, "replay")  # not an object: kept as a value
    assert odd["event_type"] is None and json.loads(odd["extra"]) == {"value": "replay"}
    flag = exports.event_row("subquery", 0, 1, 2, {"type": "x", "t_ms": True})
    assert flag["t_ms"] is None  # a boolean is not a time
    bare = exports.event_row("attention", 0, None, 0, {"type": "focus"})
    assert bare["t_ms"] is None and bare["extra"] is None


def test_the_legacy_simulated_filter_maps_to_cohorts(env, study) -> None:  # noqa: ANN001
    """``Export.rows(False|True|None)`` (the pre-issue-12 filter) still works: real only,
    simulated only, both; exclusions respected in each."""
    app = env.app
    with make_sessionmaker(env.engine)() as session:
        row = session.scalars(select(Study).where(Study.slug == SLUG)).one()
        job = exports.Export(
            sessions=app.state.sessions, resources=app.state.resources, study=row, kind="summary"
        )
    assert [r["participant_id"] for r in job.rows(False)] == [study["done"].id]
    assert list(job.rows(True)) == []
    assert [r["participant_id"] for r in job.rows(None)] == [study["done"].id]
    everyone = Cohort(kinds=("real",), include_excluded=True)
    assert {r["participant_id"] for r in job.rows(everyone)} == {
        study["done"].id,
        study["half"].id,
    }
    assert job.variants() == ["w1", "w2", "w1_perturbed", "w2_perturbed", "random"]
    assert job.columns()[: len(exports.PARTICIPANT_COLUMNS)] == exports.PARTICIPANT_COLUMNS


def test_an_unknown_export_kind_is_404_on_both_paths(env) -> None:  # noqa: ANN001
    for base in (f"/api/v1/studies/{SLUG}/export", f"/api/v1/admin/studies/{SLUG}/export"):
        for name in ("nothing.csv", "summary.xml", "psychds.tar"):
            response = env.client().get(f"{base}/{name}", headers=ADMIN)
            assert response.status_code == 404, (base, name)
    missing = env.client().get("/api/v1/admin/studies/nope/export/summary.csv", headers=ADMIN)
    assert missing.status_code == 404
    anonymous = env.client().get(f"/api/v1/admin/studies/{SLUG}/export/summary.csv")
    assert anonymous.status_code == 401
