"""The numerical steps of a participant's turn on a real database, without HTTP or the flow.

``steps.pending_work`` reads what the next step needs, ``steps.compute`` does it on plain rows,
``steps.apply`` stores the result idempotently. A participant is driven here by those three
and the ORM alone (answers are written as the flow writes them), so every branch of the steps
is reached on purpose: the first update, a continued sampler, a lost snapshot, a snapshot
stored without its selection, the end of learning, rating items needed now and ahead.
"""

from __future__ import annotations

import re
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sqlalchemy import delete, select

from app.driving.dynamics import LANE_WIDTH, ROAD_EDGES, in_collision
from app.driving.planner import query_start
from app.study.config import StudyConfig, participant_config
from app.study.db import transaction
from app.study.learning import (
    RatingItemRow,
    RatingWork,
    Result,
    UpdateWork,
    answered_queries,
    apply,
    compute,
    exclude_of,
    finish,
    new_subquery,
    pending_work,
    selections,
    snapshot_row,
    snapshots,
)
from app.study.learning import posterior as post
from app.study.learning.steps import rating_item_modes
from app.study.models import (
    Participant,
    PosteriorSnapshot,
    QuerySelection,
    RatingItem,
    ShownSubquery,
)
from tests.study.lab import Lab, make_lab_fixture  # noqa: F401 - the make_lab fixture

# --- a participant driven by the steps alone -------------------------------------------------


def test_the_steps_alone_take_a_participant_from_the_prior_to_a_rating_item(make_lab) -> None:  # noqa: ANN001
    lab = make_lab(n_queries=2, n_ratings=1)
    pid = lab.join()
    assert lab.settle(pid) == 1  # the prior and the first selection
    assert lab.count(PosteriorSnapshot, pid) == 1 and lab.count(ShownSubquery, pid) == 1
    lab.answer(pid, "A")
    assert lab.settle(pid) == 0  # query 0 is not complete: nothing to compute
    lab.answer(pid, "B")
    assert lab.settle(pid) == 1  # the update after query 0 and the selection of query 1
    lab.answer_query(pid, "BA")
    assert lab.settle(pid) == 2  # the final update (phase → rating), then rating item 0
    participant = lab.participant(pid)
    assert participant.phase == "rating"
    assert lab.count(PosteriorSnapshot, pid) == 3 and lab.count(QuerySelection, pid) == 2
    assert lab.count(RatingItem, pid) == 1
    with lab.sessions() as session:
        chosen = [s.db_query for s in selections(session=session, participant_id=pid)]
        config = participant_config(session.get_one(Participant, pid))
        assert len(set(chosen)) == 2
        assert not {config.practice_query, config.example_query} & set(chosen)
        item = session.scalars(select(RatingItem).where(RatingItem.participant_id == pid)).one()
        assert item.db_query not in chosen and item.item_index == 0
        assert pending_work(session=session, participant=session.get_one(Participant, pid)) is None


def test_each_shown_subquery_continues_the_chosen_node(make_lab) -> None:  # noqa: ANN001
    lab = make_lab(n_queries=1, n_ratings=0)
    pid = lab.join()
    lab.settle(pid)
    first = lab.answer(pid, "B")
    assert (first.subquery, first.context_node, first.node_a, first.node_b) == (1, 0, 1, 2)
    with lab.sessions() as session:
        second = session.scalars(
            select(ShownSubquery).where(
                ShownSubquery.participant_id == pid, ShownSubquery.subquery == 2
            )
        ).one()
    assert (second.context_node, second.node_a, second.node_b) == (2, 5, 6)  # B was node 2
    assert second.db_query == first.db_query and second.left in ("A", "B")


def test_learning_ends_in_done_with_the_studys_completion_code(make_lab) -> None:  # noqa: ANN001
    lab = make_lab(n_queries=1, n_ratings=0, completion_code="THANKS-42")
    pid = lab.join()
    lab.settle(pid)
    lab.answer_query(pid, "AA")
    assert lab.settle(pid) == 1
    participant = lab.participant(pid)
    assert participant.phase == "done" and participant.completion_code == "THANKS-42"
    assert participant.finished_at is not None
    assert lab.count(QuerySelection, pid) == 1  # no selection after the last query


def test_without_a_study_code_each_participant_gets_a_random_one() -> None:
    config = StudyConfig(completion_code=None)
    codes = set()
    for _ in range(20):
        participant = Participant(phase="learning")
        finish(participant, config)
        assert participant.phase == "done" and participant.finished_at is not None
        assert re.fullmatch(r"[0-9A-F]{8}", participant.completion_code)
        codes.add(participant.completion_code)
    assert len(codes) == 20


def test_applying_a_result_twice_stores_it_once(make_lab) -> None:  # noqa: ANN001
    lab = make_lab(n_queries=2, n_ratings=1)
    pid = lab.join()
    result = lab.step(pid)
    assert result.snapshot is not None and result.selection is not None
    before = [lab.count(m, pid) for m in (PosteriorSnapshot, QuerySelection, ShownSubquery)]
    with lab.sessions() as session:  # a second application, as after a retried request
        apply(session=session, participant=session.get_one(Participant, pid), result=result)
        session.commit()
    after = [lab.count(m, pid) for m in (PosteriorSnapshot, QuerySelection, ShownSubquery)]
    assert before == after == [1, 1, 1]


def test_a_rating_item_applied_twice_is_stored_once(make_lab) -> None:  # noqa: ANN001
    lab = make_lab(n_queries=1, n_ratings=2)
    pid = lab.rating_participant()
    with lab.sessions() as session:
        stored = lab.only_item(session, pid)
        again = Result(rating_item=replace(_row_of_item(stored), db_query=stored.db_query + 1))
        apply(session=session, participant=session.get_one(Participant, pid), result=again)
        session.commit()
        kept = session.scalars(select(RatingItem).where(RatingItem.participant_id == pid)).one()
        assert kept.db_query == stored.db_query  # the first one stays


def _row_of_item(item: RatingItem) -> RatingItemRow:
    return RatingItemRow(
        item_index=item.item_index,
        db_query=item.db_query,
        demo_clip=item.demo_clip,
        clips=item.clips,
        variants=item.variants,
        seconds=item.seconds,
    )


# --- crash recovery: what the work looks like when rows are missing --------------------------


def test_a_snapshot_stored_without_its_selection_is_reused_not_recomputed(make_lab) -> None:  # noqa: ANN001
    lab = make_lab(n_queries=2, n_ratings=0)
    pid = lab.join()
    with lab.sessions() as session:
        participant = session.get_one(Participant, pid)
        work = pending_work(session=session, participant=participant)
        full = compute(work=work, resources=lab.resources)
        # the process died after storing the snapshot, before the selection
        apply(session=session, participant=participant, result=Result(snapshot=full.snapshot))
        session.commit()
        work = pending_work(session=session, participant=participant)
    assert isinstance(work, UpdateWork) and work.current == full.snapshot
    resumed = compute(work=work, resources=lab.resources)
    assert resumed.snapshot is None  # nothing new to store
    assert resumed.selection.db_query == full.selection.db_query  # replayed from the seed
    assert resumed.selection.rank == full.selection.rank


def test_a_lost_previous_snapshot_is_rebuilt_from_the_answers(make_lab) -> None:  # noqa: ANN001
    lab = make_lab(n_queries=3, n_ratings=0)
    pid = lab.first_answered()
    work = lab.pending(pid)
    assert work.iteration == 1 and work.previous is not None and work.previous.iteration == 0
    continued = compute(work=work, resources=lab.resources)
    rebuilt = compute(work=replace(work, previous=None), resources=lab.resources)
    stale = replace(work.previous, state={**work.previous.state, "seen": 5})
    mismatched = compute(work=replace(work, previous=stale), resources=lab.resources)
    for other in (rebuilt, mismatched):
        assert other.snapshot.samples == continued.snapshot.samples
        assert other.snapshot.weights == continued.snapshot.weights
        assert other.selection.db_query == continued.selection.db_query


def test_a_selection_ahead_of_the_answers_means_nothing_is_pending(make_lab) -> None:  # noqa: ANN001
    lab = make_lab(n_queries=2, n_ratings=0)
    pid = lab.join()
    lab.settle(pid)
    with lab.sessions() as session:
        participant = session.get_one(Participant, pid)
        assert pending_work(session=session, participant=participant) is None
        session.execute(delete(QuerySelection).where(QuerySelection.participant_id == pid))
        session.commit()
        work = pending_work(session=session, participant=participant)
    assert isinstance(work, UpdateWork) and work.iteration == 0 and work.current is not None


def test_a_random_acquisition_stores_no_score_and_no_rank(make_lab) -> None:  # noqa: ANN001
    lab = make_lab(n_queries=2, n_ratings=0, acquisition="random")
    pid = lab.join()
    result = lab.step(pid)
    assert result.selection.acquisition == "random"
    assert result.selection.score is None and result.selection.rank is None
    with lab.sessions() as session:
        stored = session.scalars(
            select(QuerySelection).where(QuerySelection.participant_id == pid)
        ).one()
        assert stored.score is None and stored.rank is None and stored.seconds >= 0


def test_an_information_selection_stores_its_finite_score_and_rank(make_lab) -> None:  # noqa: ANN001
    lab = make_lab(n_queries=2, n_ratings=0, first_query_pool=4)
    pid = lab.join()
    first = lab.step(pid).selection
    assert np.isfinite(first.score) and 0 <= first.rank < 4
    lab.answer_query(pid, "AA")
    second = lab.step(pid).selection
    assert second.query_index == 1 and second.rank == 0  # later queries: the best
    assert second.db_query != first.db_query


# --- the rating phase ------------------------------------------------------------------------


def test_rating_items_are_planned_when_needed_and_one_ahead(make_lab) -> None:  # noqa: ANN001
    lab = make_lab(n_queries=1, n_ratings=3)
    pid = lab.join()
    lab.settle(pid)
    lab.answer_query(pid, "BB")
    lab.settle(pid)
    assert lab.count(RatingItem, pid) == 1
    assert lab.step(pid) is None  # item 0 waits for the participant
    ahead = lab.step(pid, ahead=True)
    assert ahead.rating_item.item_index == 1
    assert lab.step(pid, ahead=True) is None  # only one item ahead
    lab.rate_all(pid)
    assert lab.step(pid, ahead=True) is None  # none is waiting: the next is planned on demand
    assert lab.step(pid).rating_item.item_index == 2
    lab.rate_all(pid)
    assert lab.step(pid) is None and lab.step(pid, ahead=True) is None  # all three planned
    with lab.sessions() as session:
        items = session.scalars(select(RatingItem).where(RatingItem.participant_id == pid)).all()
        demos = [item.db_query for item in items]
        chosen = [s.db_query for s in selections(session=session, participant_id=pid)]
    assert len(set(demos)) == 3 and not set(demos) & set(chosen)


def test_a_rating_item_shows_the_estimate_its_perturbation_and_a_random_one(make_lab) -> None:  # noqa: ANN001
    lab = make_lab(n_queries=1, n_ratings=1)
    pid = lab.rating_participant()
    with lab.sessions() as session:
        item = lab.only_item(session, pid)
        final = snapshot_row(session=session, participant_id=pid, iteration=1)
        config = participant_config(session.get_one(Participant, pid))
    assert len(item.clips) == 2 * config.modes + 1
    assert {clip["id"] for clip in item.clips} == set(item.variants)
    assert all(re.fullmatch(r"[0-9a-f]{12}", clip["id"]) for clip in item.clips)
    assert item.demo_clip["id"] == f"{item.db_query}:0"
    w_hat = post.mean_reward_weights(config.model_spec(), snapshots.row_of(final))
    by_name = {v["variant"]: np.array(v["w"]) for v in item.variants.values()}
    assert set(by_name) == {"w1", "w2", "w1_perturbed", "w2_perturbed", "random"}
    # The estimate of each mode is shown as it is, brought into the unit ball the rating
    # clips' penalty is tuned for (one factor for all modes; prior_bound 5 lets ‖ŵ_j‖ pass 1).
    top = max(1.0, float(np.linalg.norm(w_hat, axis=1).max()))
    assert config.prior_bound == 5
    for j in range(config.modes):
        np.testing.assert_allclose(by_name[f"w{j + 1}"], w_hat[j] / top)
        assert not np.allclose(by_name[f"w{j + 1}_perturbed"], w_hat[j] / top)
    db = lab.resources.query_db(config)
    ego, env = query_start(db, item.db_query)  # the demo ends on the road, clear of the car
    assert abs(ego[0]) < ROAD_EDGES[1] - LANE_WIDTH / 2 and not in_collision(ego, env.state)


def test_rating_work_is_none_outside_the_rating_phase(make_lab) -> None:  # noqa: ANN001
    lab = make_lab(n_queries=1, n_ratings=1)
    for phase in ("consent", "instructions", "done"):
        pid = lab.join(phase=phase, seed=len(phase))
        with lab.sessions() as session:
            participant = session.get_one(Participant, pid)
            assert pending_work(session=session, participant=participant) is None
            assert pending_work(session=session, participant=participant, ahead=True) is None


def test_pending_work_carries_the_participants_exclusions(make_lab) -> None:  # noqa: ANN001
    lab = make_lab(n_queries=2, n_ratings=1, practice_query=7, example_query=3)
    pid = lab.first_answered()
    with lab.sessions() as session:
        participant = session.get_one(Participant, pid)
        work = pending_work(session=session, participant=participant)
        first = selections(session=session, participant_id=pid)[0].db_query
    assert work.exclude == sorted({3, 7, first})
    assert work.seed == 4242 and work.participant_id == pid
    assert [a.choices for a in work.answered] == [["A", "B"]]


# --- pure helpers ----------------------------------------------------------------------------


def test_answered_queries_stop_at_the_first_incomplete_query(make_lab) -> None:  # noqa: ANN001
    lab = make_lab()
    pid = lab.join()
    with transaction(lab.sessions) as session:
        participant = session.get_one(Participant, pid)
        rows = [
            new_subquery(participant, 0, 1, 11, 0),
            new_subquery(participant, 0, 2, 11, 1),
            new_subquery(participant, 1, 1, 22, 0),
            new_subquery(participant, 1, 2, 22, 2),  # unanswered
            new_subquery(participant, 2, 1, 33, 0),
        ]
        for row, choice in zip(rows, ["B", "A", "A", None, "B"], strict=True):
            row.choice = choice
        session.add_all(rows)
    with lab.sessions() as session:
        got = answered_queries(session=session, participant_id=pid, s=2)
        assert [(a.db_query, a.choices) for a in got] == [(11, ["B", "A"])]
        assert answered_queries(session=session, participant_id="nobody", s=2) == []
        open_row = session.scalars(
            select(ShownSubquery).where(
                ShownSubquery.choice.is_(None), ShownSubquery.participant_id == pid
            )
        ).one()
        open_row.choice = "B"
        session.commit()
        got = answered_queries(session=session, participant_id=pid, s=2)
        assert [(a.db_query, a.choices) for a in got] == [(11, ["B", "A"]), (22, ["A", "B"])]


def test_new_subquery_nodes_and_side_replay_from_the_seed() -> None:
    participant = Participant(id="p", seed=99)
    row = new_subquery(participant, 3, 2, 50, 2)
    assert (row.query_index, row.subquery, row.db_query) == (3, 2, 50)
    assert (row.context_node, row.node_a, row.node_b) == (2, 5, 6)
    sides = [new_subquery(participant, q, 1, 0, 0).left for q in range(40)]
    assert sides == [new_subquery(participant, q, 1, 0, 0).left for q in range(40)]
    assert set(sides) == {"A", "B"}  # drawn, not fixed
    other = [new_subquery(Participant(id="p", seed=100), q, 1, 0, 0).left for q in range(40)]
    assert other != sides


def test_exclude_of_adds_the_practice_and_example_queries_once() -> None:
    config = StudyConfig(practice_query=4, example_query=1)
    assert exclude_of(config, [9, 4, 9, 2]) == [1, 2, 4, 9]
    assert exclude_of(config, []) == [1, 4]


@settings(max_examples=80, deadline=None)
@given(k=st.integers(2, 6), data=st.data(), seed=st.integers(0, 2**31 - 1))
def test_rating_modes_cover_every_mode_equally_in_turn(k, data, seed) -> None:  # noqa: ANN001
    r = data.draw(st.integers(1, k - 1))
    config = StudyConfig(modes=k, rating_modes=r)
    counts = np.zeros(k, dtype=int)
    for item in range(k):  # k items show k r modes: each mode r times
        modes = rating_item_modes(config, seed, item)
        assert modes == sorted(set(modes)) and len(modes) == r
        assert all(0 <= m < k for m in modes)
        assert modes == rating_item_modes(config, seed, item)  # replays from the seed
        counts[modes] += 1
    assert np.all(counts == r)


@pytest.mark.parametrize("r", [0, 3])
def test_all_modes_are_rated_with_r_zero_or_k(r) -> None:  # noqa: ANN001
    assert rating_item_modes(StudyConfig(modes=3, rating_modes=r), 1, 0) is None


def test_rating_work_is_plain_data(make_lab) -> None:  # noqa: ANN001
    """The work crosses to a planner process: it is made of plain values, no ORM object."""
    import pickle

    lab = make_lab(n_queries=1, n_ratings=1)
    pid = lab.first_answered()
    lab.step(pid)  # the final update only
    with lab.sessions() as session:
        work = pending_work(session=session, participant=session.get_one(Participant, pid))
    assert isinstance(work, RatingWork) and work.final.iteration == 1
    copy = pickle.loads(pickle.dumps(work))
    assert copy == work and not isinstance(work.final, PosteriorSnapshot)


@pytest.mark.parametrize("jumps", ["yes", "no"])
def test_the_mode_jumps_setting_reaches_the_sampler(make_lab, jumps) -> None:  # noqa: ANN001
    # Three queries answered so the SMC resamples and moves; with "yes" each move stage ends
    # with a mode-jump step (counted in the snapshot's diagnostics), with "no" there is none.
    # A continued sampler and one rebuilt from the answers agree either way.
    lab = make_lab(n_queries=4, n_ratings=0, mode_jumps=jumps)
    pid = lab.join()
    lab.settle(pid)
    moved = jumped = 0
    for choices in ("AB", "BA", "AA"):
        lab.answer_query(pid, choices)
        with lab.sessions() as session:
            work = pending_work(session=session, participant=session.get_one(Participant, pid))
        assert work.config.mode_jumps == jumps
        continued = compute(work=work, resources=lab.resources)
        rebuilt = compute(work=replace(work, previous=None), resources=lab.resources)
        assert rebuilt.snapshot.samples == continued.snapshot.samples
        diagnostics = continued.snapshot.diagnostics
        moved += diagnostics["smc_stages"]
        jumped += diagnostics.get("smc_jumps", 0)
        lab.settle(pid)
    assert moved > 0
    assert (jumped > 0) == (jumps == "yes")
