"""Recruitment services on a real database: the time estimate, admission (target size and
quotas, who counts), the time limit, the configuration lock and its versions, clone."""

from __future__ import annotations

from dataclasses import replace
from datetime import timedelta

import pytest
from sqlalchemy import select

from app.study import studies
from app.study.config import StudyConfig
from app.study.db import make_sessionmaker, transaction
from app.study.errors import BadInputError, ConflictError
from app.study.learning.runtime import LearningRuntime
from app.study.models import Exclusion, StudyConfigVersion, utcnow
from app.study.research import admin
from app.study.session import conditions, participants, recruitment
from tests.web.helpers import SLUG


def sessions(env):  # noqa: ANN001, ANN201
    return make_sessionmaker(env.engine)


def add(session, study, *, phase="consent", minutes_ago=0, seen_minutes_ago=0, **kind):  # noqa: ANN001, ANN003, ANN201
    """A participant of ``study`` in ``phase``, joined ``minutes_ago``."""
    p = participants.new_participant(session=session, study=study, **kind)
    p.phase = phase
    p.created_at = utcnow() - timedelta(minutes=minutes_ago)
    p.last_seen_at = utcnow() - timedelta(minutes=seen_minutes_ago)
    if phase == "done":
        p.finished_at = p.created_at + timedelta(minutes=minutes_ago / 2 if minutes_ago else 5)
    if phase != "consent":
        p.consented_at = p.created_at
    session.flush()
    return p


def study_of(session):  # noqa: ANN001, ANN201
    return studies.get(session=session, slug=SLUG)


def set_config(session, **changes: object) -> None:  # noqa: ANN001
    study = study_of(session)
    study.config = {**study.config, **changes}
    session.flush()


# --- the time estimate -----------------------------------------------------------------------


def test_the_estimate_of_the_default_configuration_is_worked_out_by_hand():
    config = StudyConfig()  # k = 2, s = 2, N = 10, 3 rating items of 2·2 + 1 clips
    subquery = 3 * 5 + 5  # a context and two 5-s options, then 5 s to decide
    learning = 10 * (2 * subquery + 1)
    rating = 5 + 5 * (5 + 4)  # a demo, then five clips watched and rated
    seconds = 90 + 5 + subquery + learning + 3 * rating
    assert recruitment.estimated_seconds(config) == pytest.approx(seconds)
    assert recruitment.time_estimate_minutes(config) == 12  # 675 s, rounded up
    assert recruitment.time_estimate_minutes(config, measured=601.0) == 11
    assert recruitment.time_estimate_minutes(config, measured=0.0) == 1


def test_the_estimate_grows_with_the_queries_the_sub_queries_and_the_ratings():
    base = StudyConfig()
    more = [
        replace(base, n_queries=40),
        replace(base, subqueries=3),
        replace(base, n_ratings=10),
        replace(base, modes=3),
    ]
    for config in more:
        assert recruitment.estimated_seconds(config) > recruitment.estimated_seconds(base)
    assert recruitment.estimated_seconds(replace(base, rating_modes=1)) < (
        recruitment.estimated_seconds(base)
    )


def test_the_measured_median_needs_three_real_completions(env) -> None:  # noqa: ANN001
    with transaction(sessions(env)) as session:
        study = study_of(session)
        add(session, study, phase="done", minutes_ago=20)  # 10 min
        add(session, study, phase="done", minutes_ago=40)  # 20 min
        add(session, study, phase="done", minutes_ago=200, pilot=True)  # never counted
        add(session, study, phase="done", minutes_ago=200, simulated=True)
        assert recruitment.measured_median_seconds(session=session, study=study) is None
        assert recruitment.time_estimate(session=session, study=study)["source"] == "configuration"
        add(session, study, phase="done", minutes_ago=60)  # 30 min
        assert recruitment.measured_median_seconds(session=session, study=study) == 1200
        assert recruitment.time_estimate(session=session, study=study) == {
            "minutes": 20,
            "source": "measured median",
        }


# --- admission: target size and quotas -------------------------------------------------------


def test_the_target_counts_real_completions_and_active_participants_only(env) -> None:  # noqa: ANN001
    with transaction(sessions(env)) as session:
        set_config(session, target_size=2)
        study = study_of(session)
        add(session, study, phase="done", pilot=True)
        add(session, study, phase="done", simulated=True)
        add(session, study, phase="done", preview=True)
        add(session, study, phase="learning", seen_minutes_ago=45)  # abandoned: no place
        add(session, study, phase="declined")
        assert not recruitment.admission(session=session, study=study).full
        add(session, study, phase="done")
        active = add(session, study, phase="learning")  # holds a place
        admission = recruitment.admission(session=session, study=study)
        assert (admission.completed, admission.active, admission.full) == (1, 1, True)
        with pytest.raises(recruitment.StudyFullError) as caught:
            participants.check_newcomer(session=session, study=study)
        assert caught.value.status == 403 and "all the participants it needs" in caught.value.detail
        participants.check_newcomer(session=session, study=study, pilot=True)  # pilots may
        session.add(
            Exclusion(study_id=study.id, participant_id=active.id, rule="manual", reason="x")
        )
        session.flush()
        assert not recruitment.admission(session=session, study=study).full  # a place again


def test_quotas_steer_assignment_and_fill_the_study(env) -> None:  # noqa: ANN001
    with transaction(sessions(env)) as session:
        set_config(session, conditions=[{"name": "a", "quota": 1}, {"name": "b", "quota": 2}])
        study = study_of(session)
        first = add(session, study, phase="done", condition="a")
        assert conditions.quotas(study) == {"a": 1, "b": 2}
        for _ in range(5):  # a is at its quota: every real newcomer goes to b
            p = participants.new_participant(session=session, study=study)
            assert p.condition == "b"
            session.delete(p)
            session.flush()
        pilot = participants.new_participant(session=session, study=study, pilot=True)
        assert pilot.condition in ("a", "b")  # pilots are balanced among themselves
        add(session, study, phase="learning", condition="b")
        assert not recruitment.admission(session=session, study=study).full
        add(session, study, phase="done", condition="b")
        admission = recruitment.admission(session=session, study=study)
        assert admission.quotas_reached and admission.full and not admission.target_reached
        assert [c["completed"] + c["active"] for c in admission.per_condition] == [1, 2]
        first.phase = "timed_out"  # ended without completing: its place is free again
        session.flush()
        assert not recruitment.admission(session=session, study=study).full


def test_quotas_that_cannot_reach_the_target_are_refused():
    config = StudyConfig(target_size=10, quota=3, conditions=[{"name": "a"}, {"name": "b"}])
    with pytest.raises(BadInputError) as caught:
        config.validate()
    assert caught.value.field == "quota" and "6" in caught.value.detail
    replace(config, quota=5).validate()  # 5 + 5 reaches 10
    replace(config, quota=0).validate()  # no quotas
    replace(config, conditions=[{"name": "a", "quota": 3}, {"name": "b", "quota": 0}]).validate()


# --- the time limit --------------------------------------------------------------------------


def test_sessions_past_the_limit_are_timed_out_and_excluded_once(env) -> None:  # noqa: ANN001
    with transaction(sessions(env)) as session:
        set_config(session, max_minutes=60)
        study = study_of(session)
        late = add(session, study, phase="learning", minutes_ago=61)
        late_pilot = add(session, study, phase="consent", minutes_ago=90, pilot=True)
        fresh = add(session, study, phase="learning", minutes_ago=59)
        finished = add(session, study, phase="done", minutes_ago=600)
        preview = add(session, study, phase="learning", minutes_ago=600, preview=True)
        excluded = add(session, study, phase="rating", minutes_ago=61)
        session.add(
            Exclusion(study_id=study.id, participant_id=excluded.id, rule="manual", reason="r")
        )
        session.flush()
        assert recruitment.mark_timed_out(session=session, study=study) == 3
        assert recruitment.mark_timed_out(session=session, study=study) == 0  # once
        phases = {p.id: p.phase for p in (late, late_pilot, fresh, finished, preview, excluded)}
        assert phases == {
            late.id: "timed_out",
            late_pilot.id: "timed_out",
            fresh.id: "learning",
            finished.id: "done",
            preview.id: "learning",
            excluded.id: "timed_out",
        }
        rows = {e.participant_id: e for e in session.scalars(select(Exclusion))}
        assert rows[late.id].rule == "timed_out" and "60 minutes" in rows[late.id].reason
        assert rows[excluded.id].rule == "manual"  # the earlier reason stays


def test_no_time_limit_marks_nothing(env) -> None:  # noqa: ANN001
    with transaction(sessions(env)) as session:
        set_config(session, max_minutes=0)
        study = study_of(session)
        add(session, study, phase="learning", minutes_ago=100_000)
        assert recruitment.mark_timed_out(session=session, study=study) == 0


# --- locking, versions, clone ----------------------------------------------------------------


def test_pilot_and_preview_participants_do_not_lock_the_configuration(env) -> None:  # noqa: ANN001
    with transaction(sessions(env)) as session:
        study = study_of(session)
        add(session, study, phase="learning", pilot=True)
        add(session, study, phase="learning", preview=True)
        add(session, study, phase="learning", simulated=True)
        assert not admin.has_started(session=session, study=study)
        add(session, study, phase="learning")
        assert admin.has_started(session=session, study=study)


def test_after_the_start_only_texts_and_recruitment_change_and_each_is_versioned(
    env,  # noqa: ANN001
) -> None:
    resources = LearningRuntime()
    try:
        with transaction(sessions(env)) as session:
            set_config(session, conditions=[{"name": "a"}, {"name": "b", "samples": 100}])
            add(session, study_of(session), phase="learning")

            def update(**config: object):  # noqa: ANN202
                return admin.update_study(
                    session=session, slug=SLUG, resources=resources, config=config
                )

            with pytest.raises(ConflictError) as caught:
                update(n_queries=5, consent_title="New title")
            assert (
                caught.value.field == "n_queries" and "n_queries is locked" in caught.value.detail
            )
            quota_only = [{"name": "a", "quota": 3}, {"name": "b", "samples": 100, "quota": 2}]
            study = update(consent_title="Fixed typo", target_size=5, conditions=quota_only)
            assert study.config["consent_title"] == "Fixed typo"
            with pytest.raises(ConflictError) as caught:
                update(conditions=[{"name": "a"}, {"name": "b", "samples": 200}])
            assert "conditions" in caught.value.detail
            study = update(n_queries=study.config["n_queries"], max_minutes=30)  # unchanged: fine
            rows = session.scalars(
                select(StudyConfigVersion).where(StudyConfigVersion.study_id == study.id)
            ).all()
            assert [(r.version, r.changed) for r in rows] == [
                (1, []),
                (2, ["consent_title", "target_size", "conditions"]),
                (3, ["max_minutes"]),
            ]
            assert rows[-1].config == study.config and study.config_version == 3
    finally:
        resources.close()


def test_a_clone_has_the_configuration_a_new_pilot_key_and_no_participants(env) -> None:  # noqa: ANN001
    resources = LearningRuntime()
    try:
        with transaction(sessions(env)) as session:
            original = study_of(session)
            add(session, original, phase="done")
            copy = admin.clone_study(
                session=session, slug=SLUG, new_slug="copy", name="Copy", resources=resources
            )
            assert copy.status == "draft" and copy.participants == []
            same = {k: v for k, v in copy.config.items() if k != "pilot_key"}
            assert same == {k: v for k, v in original.config.items() if k != "pilot_key"}
            assert (
                copy.config["pilot_key"]
                and copy.config["pilot_key"] != original.config["pilot_key"]
            )
            with pytest.raises(ConflictError):
                admin.clone_study(
                    session=session, slug=SLUG, new_slug="copy", name="X", resources=resources
                )
            with pytest.raises(BadInputError):
                admin.clone_study(
                    session=session, slug=SLUG, new_slug="Bad Slug", name="X", resources=resources
                )
            versions = admin.config_versions(session=session, slug="copy")
            assert [(v.version, v.changed) for v in versions] == [(1, [])]
    finally:
        resources.close()


def test_the_pilot_key_is_compared_exactly(env) -> None:  # noqa: ANN001
    with transaction(sessions(env)) as session:
        study = study_of(session)
        key = study.config["pilot_key"]
        assert len(key) >= 20 and recruitment.pilot_key_matches(study, key)
        for wrong in (None, "", key[:-1], key + "x", key.upper()):
            assert not recruitment.pilot_key_matches(study, wrong)
