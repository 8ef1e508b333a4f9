"""A participant's model evidence (issue 29 item 2) through the server, on a real database
file: stored when the learning phase ends, equal to a direct ``model_evidence`` replay on the
stored answers and seed (the study model's figure the live sampler's, itself equal to the SMC
replayed from the seed); computed on first view for a participant stored before it existed
(and stored then, once); shown on the participant page, in the summary export, the Psych-DS
package and the analysis per condition; deleted with the participant."""

from __future__ import annotations

import csv
import io
import zipfile

import numpy as np
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.core.evidence import model_evidence
from app.study import learning
from app.study.config import participant_config
from app.study.learning import posterior as post
from app.study.learning import snapshots
from app.study.learning.runtime import LearningRuntime
from app.study.models import Participant as ParticipantRow
from app.study.models import ParticipantEvidence, PosteriorSnapshot
from app.study.research import psychds
from tests.web.helpers import ADMIN, SLUG, Participant, logged_in

N_QUERIES = 2


def finish(env, choices: str = "ABBA") -> str:  # noqa: ANN001
    p = Participant(env.client())
    p.to_learning()
    for choice in choices:
        state = p.answer_current(choice)
    assert state["phase"] == "done", state
    return p.id


def replay(env, pid: str, *, live: bool) -> tuple:  # noqa: ANN001
    """``model_evidence`` on the participant's stored answers and seed (the study model's
    figure from the live SMC replayed from the seed when ``live``, else replayed by it), and
    the SMC's own replay of its log evidence."""
    with Session(env.engine) as session:
        participant = session.get_one(ParticipantRow, pid)
        config = participant_config(participant)
        answered = learning.answered_queries(
            session=session, participant_id=pid, s=config.subqueries
        )
        seed = participant.seed
    spec, db = config.model_spec(), LearningRuntime().query_db(config)
    prior = post.study_prior(spec, config.prior, config.prior_bound)
    jumps = config.mode_jumps == "yes"
    smc, _ = post.recompute(spec, db, seed, config.samples, answered, prior, mode_jumps=jumps)
    evidence = model_evidence(
        spec,
        post.answer_data(spec, db, answered),
        prior_bound=config.prior_bound,
        samples=config.samples,
        seed=seed,
        mode_jumps=jumps,
        log_evidence=smc.log_evidence if live else None,
    )
    return evidence, smc.log_evidence


def summary_rows(env) -> list[dict]:  # noqa: ANN001
    url = f"/api/v1/admin/studies/{SLUG}/export/summary.json"
    response = env.client().get(url, headers=ADMIN)
    assert response.status_code == 200, response.text
    return response.json()


def stored_rows(env, pid: str) -> list[ParticipantEvidence]:  # noqa: ANN001
    with Session(env.engine) as session:
        stmt = select(ParticipantEvidence).where(ParticipantEvidence.participant_id == pid)
        return list(session.scalars(stmt))


def test_the_evidence_is_stored_when_learning_ends_and_replays(make_env) -> None:  # noqa: ANN001
    env = make_env(n_queries=N_QUERIES, n_ratings=0)
    pid = finish(env)
    [row] = stored_rows(env, pid)
    expected, sampler = replay(env, pid, live=True)
    assert row.iteration == N_QUERIES and row.source == "sampler" and row.samples == 200
    assert row.log_evidence == sampler  # the live sampler's, as the SMC replays it
    assert row.log_evidence == expected.log_evidence
    assert row.log_evidence_one_mode == expected.log_evidence_one_mode
    assert row.log_evidence_no_switch == expected.log_evidence_no_switch
    assert np.isfinite(row.log_evidence) and row.log_evidence < 0  # log of a probability
    # every export and page shows these figures
    [summary] = summary_rows(env)
    assert summary["log_evidence"] == row.log_evidence
    assert summary["log_evidence_one_mode"] == row.log_evidence_one_mode
    assert summary["log_evidence_no_switch"] == row.log_evidence_no_switch
    assert summary["log_bf_one_mode"] == pytest.approx(expected.log_bf_one_mode, abs=1e-12)
    assert summary["log_bf_no_switch"] == pytest.approx(expected.log_bf_no_switch, abs=1e-12)
    assert summary["evidence_source"] == "sampler"
    admin = logged_in(env)
    detail = admin.get(f"/admin/participants/{pid}.json").json()["evidence"]
    assert detail["log_bf_switching"] == pytest.approx(expected.log_bf_switching, abs=1e-12)
    assert detail["favours_switching"] == {
        "1.0": expected.log_bf_switching > 1,
        "2.3": expected.log_bf_switching > 2.3,
    }
    page = admin.get(f"/admin/participants/{pid}").text
    assert f'data-test="log-bf-one-mode">{expected.log_bf_one_mode:.2f}<' in page
    assert f'data-test="log-bf-no-switch">{expected.log_bf_no_switch:.2f}<' in page
    assert "Above 1 (odds ≈ 2.7 : 1)" in page and "above 2.3 (odds 10 : 1)" in page
    assert len(stored_rows(env, pid)) == 1  # viewing stored nothing more


def test_a_participant_stored_before_gets_the_evidence_on_first_view(make_env) -> None:  # noqa: ANN001
    """Learning ended before the evidence existed: no row and no log_z in the snapshots. The
    first view replays it (the study model too), stores it once; later views read it."""
    env = make_env(n_queries=N_QUERIES, n_ratings=0)
    pid = finish(env, "BBAA")
    with Session(env.engine) as session:
        for row in session.scalars(
            select(ParticipantEvidence).where(ParticipantEvidence.participant_id == pid)
        ):
            session.delete(row)
        for snap in session.scalars(
            select(PosteriorSnapshot).where(PosteriorSnapshot.participant_id == pid)
        ):
            state = snapshots.decode_state(snap)
            buf = io.BytesIO()
            np.savez(buf, **{k: state[k] for k in ("particles", "log_w", "loglik")})
            snap.state_arrays = buf.getvalue()
        session.commit()
    assert stored_rows(env, pid) == []
    expected, _ = replay(env, pid, live=False)
    admin = logged_in(env)
    shown = admin.get(f"/admin/participants/{pid}.json").json()["evidence"]
    [row] = stored_rows(env, pid)
    assert row.source == "replay" and shown["source"] == "replay"
    assert row.log_evidence == expected.log_evidence == shown["log_evidence"]
    assert row.log_evidence_one_mode == expected.log_evidence_one_mode
    assert row.log_evidence_no_switch == expected.log_evidence_no_switch
    again = admin.get(f"/admin/participants/{pid}.json").json()["evidence"]
    assert again == shown and [r.id for r in stored_rows(env, pid)] == [row.id]


def test_the_summary_export_computes_it_for_a_participant_stored_before(make_env) -> None:  # noqa: ANN001
    env = make_env(n_queries=N_QUERIES, n_ratings=0)
    pid = finish(env, "AAAA")
    with Session(env.engine) as session:
        session.delete(session.scalars(select(ParticipantEvidence)).one())
        session.commit()
    [summary] = summary_rows(env)
    [row] = stored_rows(env, pid)
    assert row.source == "sampler"  # the final snapshot still holds the sampler's figure
    expected, _ = replay(env, pid, live=True)
    assert summary["log_evidence_no_switch"] == expected.log_evidence_no_switch
    assert summary["log_bf_no_switch"] == pytest.approx(expected.log_bf_no_switch, abs=1e-12)


def test_a_participant_still_learning_has_no_evidence(make_env) -> None:  # noqa: ANN001
    env = make_env(n_queries=N_QUERIES, n_ratings=0)
    p = Participant(env.client())
    p.to_learning()
    p.answer_current("A")
    p.answer_current("B")  # one query of two
    [summary] = summary_rows(env)
    assert summary["log_evidence"] is None and summary["evidence_source"] is None
    assert logged_in(env).get(f"/admin/participants/{p.id}.json").json()["evidence"] is None
    assert stored_rows(env, p.id) == []


def test_the_analysis_counts_who_favours_switching_per_condition(make_env) -> None:  # noqa: ANN001
    conditions = [{"name": "a"}, {"name": "b"}]
    env = make_env(n_queries=N_QUERIES, n_ratings=0, conditions=conditions)
    ids = [finish(env, choices) for choices in ("ABBA", "BBBB", "ABAB")]
    with Session(env.engine) as session:
        condition = {pid: session.get_one(ParticipantRow, pid).condition for pid in ids}
    switching = {pid: replay(env, pid, live=True)[0].log_bf_switching for pid in ids}
    data = logged_in(env).get(f"/admin/studies/{SLUG}/analysis.json").json()
    assert data["switching"]["n"] == 3
    for group in data["by_condition"]:
        mine = [pid for pid in ids if condition[pid] == group["condition"]]
        assert group["switching"]["n"] == len(mine)
        counts = {t["threshold"]: t["n_favour"] for t in group["switching"]["thresholds"]}
        assert counts == {t: sum(switching[pid] > t for pid in mine) for t in (1.0, 2.3)}
    page = logged_in(env).get(f"/admin/studies/{SLUG}/analysis").text
    assert "Favour switching (log BF &gt; 2.3)" in page


def test_the_psychds_package_describes_the_evidence_columns(make_env) -> None:  # noqa: ANN001
    env = make_env(n_queries=N_QUERIES, n_ratings=0)
    pid = finish(env)
    response = env.client().get(f"/api/v1/admin/studies/{SLUG}/export/psychds.zip", headers=ADMIN)
    assert response.status_code == 200, response.text
    zf = zipfile.ZipFile(io.BytesIO(response.content))
    name = psychds.data_file_name(SLUG, "summary")
    [row] = list(csv.DictReader(io.StringIO(zf.read(name).decode("utf-8"))))
    [stored] = stored_rows(env, pid)
    assert float(row["log_evidence"]) == pytest.approx(stored.log_evidence, abs=1e-9)
    codebook = zf.read("codebook.md").decode("utf-8")
    for column in (
        "log_evidence",
        "log_evidence_one_mode",
        "log_evidence_no_switch",
        "log_bf_one_mode",
        "log_bf_no_switch",
        "evidence_source",
    ):
        line = next(x for x in codebook.splitlines() if x.startswith(f"| `{column}` |"))
        assert "undocumented" not in line
    assert "nats" in next(x for x in codebook.splitlines() if x.startswith("| `log_bf_one_mode`"))


def test_deleting_a_participant_deletes_their_evidence(make_env) -> None:  # noqa: ANN001
    env = make_env(n_queries=N_QUERIES, n_ratings=0)
    pid = finish(env)
    assert len(stored_rows(env, pid)) == 1
    response = env.client().delete(f"/api/v1/admin/participants/{pid}", headers=ADMIN)
    assert response.status_code == 200, response.text
    assert response.json()["deleted"]["participant_evidence"] == 1
    assert stored_rows(env, pid) == []
