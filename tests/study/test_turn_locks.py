"""The locks of a participant's turn and background planning, without HTTP.

``runtime.ParticipantLocks`` queues one participant's threads and lets others through;
``turn.locked`` reloads the participant under both locks; ``turn.prepare_rating_item`` plans
without a lock and stores under both, unless the participant finished or was deleted while it
planned. The interleavings are made real by the ``hold`` a caller passes in: it runs the other
party's commit at the moment the turn takes its lock.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager

import pytest
from sqlalchemy import delete, func, select

from app.study.db import transaction
from app.study.learning import runtime
from app.study.models import Participant, RatingItem
from app.study.session import turn
from tests.study.lab import Lab, make_lab_fixture  # noqa: F401 - the make_lab fixture

WAIT_S = 30.0  # generous: the machine may be loaded; a pass never waits this long


# --- ParticipantLocks ------------------------------------------------------------------------


def test_one_participants_threads_take_turns() -> None:
    locks = runtime.ParticipantLocks()
    inside, release, second_in = threading.Event(), threading.Event(), threading.Event()
    order: list[str] = []

    def first() -> None:
        with locks.hold("p1"):
            order.append("first in")
            inside.set()
            assert release.wait(WAIT_S)
            order.append("first out")

    def second() -> None:
        assert inside.wait(WAIT_S)
        with locks.hold("p1"):
            order.append("second in")
            second_in.set()

    threads = [threading.Thread(target=first), threading.Thread(target=second)]
    for t in threads:
        t.start()
    assert inside.wait(WAIT_S)
    assert not second_in.wait(0.3)  # still queued behind the first
    release.set()
    assert second_in.wait(WAIT_S)
    for t in threads:
        t.join(WAIT_S)
    assert order == ["first in", "first out", "second in"]


def test_other_participants_are_not_held_up() -> None:
    locks = runtime.ParticipantLocks()
    inside, release, other_done = threading.Event(), threading.Event(), threading.Event()

    def holder() -> None:
        with locks.hold("busy"):
            inside.set()
            release.wait(WAIT_S)

    def other() -> None:
        with locks.hold("someone-else"):
            other_done.set()

    threading.Thread(target=holder).start()
    assert inside.wait(WAIT_S)
    threading.Thread(target=other).start()
    try:
        assert other_done.wait(WAIT_S)  # while "busy" still holds its lock
    finally:
        release.set()


def test_a_lock_is_released_when_the_block_fails() -> None:
    locks = runtime.ParticipantLocks()
    with pytest.raises(RuntimeError), locks.hold("p"):
        raise RuntimeError("the action failed")
    acquired = threading.Event()

    def again() -> None:
        with locks.hold("p"):
            acquired.set()

    threading.Thread(target=again).start()
    assert acquired.wait(WAIT_S)


def test_many_threads_of_one_participant_never_overlap() -> None:
    locks = runtime.ParticipantLocks()
    active, peak, guard = [0], [0], threading.Lock()
    start = threading.Barrier(8)

    def work() -> None:
        start.wait(WAIT_S)
        for _ in range(50):
            with locks.hold("same"):
                with guard:
                    active[0] += 1
                    peak[0] = max(peak[0], active[0])
                with guard:
                    active[0] -= 1

    threads = [threading.Thread(target=work) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(WAIT_S)
    assert peak[0] == 1 and active[0] == 0


# --- locked: the participant reloaded under both locks ---------------------------------------


def test_locked_reloads_what_another_session_committed(make_lab) -> None:  # noqa: ANN001
    lab = make_lab()
    pid = lab.join()
    locks = runtime.ParticipantLocks()
    with lab.sessions() as session:
        stale = session.get_one(Participant, pid)
        assert stale.phase == "learning"
        session.commit()
        with lab.sessions() as other:
            other.get_one(Participant, pid).phase = "rating"
            other.commit()
        with turn.locked(session, pid, locks.hold) as participant:
            assert participant is stale and participant.phase == "rating"


def test_locked_yields_none_for_a_participant_that_does_not_exist(make_lab) -> None:  # noqa: ANN001
    lab = make_lab()
    locks = runtime.ParticipantLocks()
    with lab.sessions() as session, turn.locked(session, "no-such-id", locks.hold) as p:
        assert p is None


# --- prepare_rating_item: plan unlocked, store locked ----------------------------------------


def _hold_then(lab: Lab, locks: runtime.ParticipantLocks, change) -> runtime.Hold:  # noqa: ANN001
    """A ``hold`` that runs ``change(participant_id)`` (another party's committed change) as
    the turn takes the participant's lock, as if it happened while the item was planned."""

    @contextmanager
    def hold(participant_id: str) -> Iterator[None]:
        change(participant_id)
        with locks.hold(participant_id):
            yield

    return hold


def _items(lab: Lab, pid: str) -> int:
    return lab.count(RatingItem, pid)


def test_the_item_ahead_is_stored_under_the_locks(make_lab) -> None:  # noqa: ANN001
    lab = make_lab(n_queries=1, n_ratings=2)
    pid = lab.join()
    lab.to_rating(pid)
    assert lab.prepare(pid) is False  # ahead, not urgent
    assert _items(lab, pid) == 2
    assert lab.prepare(pid) is None  # both planned


def test_the_item_waited_for_is_urgent(make_lab) -> None:  # noqa: ANN001
    lab = make_lab(n_queries=1, n_ratings=2)
    pid = lab.join()
    lab.settle(pid)
    lab.answer_query(pid, "AB")
    lab.step(pid)  # the final update only: the participant waits for item 0
    assert lab.prepare(pid) is True
    assert _items(lab, pid) == 1


def test_an_item_planned_for_a_participant_who_finished_meanwhile_is_dropped(make_lab) -> None:  # noqa: ANN001
    lab = make_lab(n_queries=1, n_ratings=2)
    pid = lab.join()
    lab.to_rating(pid)
    locks = runtime.ParticipantLocks()

    def finish(participant_id: str) -> None:
        with transaction(lab.sessions) as session:
            session.get_one(Participant, participant_id).phase = "done"

    hold = _hold_then(lab, locks, finish)
    assert lab.prepare(pid, hold) is None
    assert _items(lab, pid) == 1  # nothing stored after the participant finished


def test_an_item_planned_for_a_participant_deleted_meanwhile_is_dropped(make_lab) -> None:  # noqa: ANN001
    lab = make_lab(n_queries=1, n_ratings=2)
    pid = lab.join()
    lab.to_rating(pid)
    locks = runtime.ParticipantLocks()

    def remove(participant_id: str) -> None:
        with transaction(lab.sessions) as session:
            session.execute(delete(Participant).where(Participant.id == participant_id))

    hold = _hold_then(lab, locks, remove)
    assert lab.prepare(pid, hold) is None
    with lab.sessions() as session:
        assert session.scalar(select(func.count()).select_from(RatingItem)) == 0  # cascaded


def test_an_item_stored_by_the_request_meanwhile_is_not_stored_twice(make_lab) -> None:  # noqa: ANN001
    lab = make_lab(n_queries=1, n_ratings=2)
    pid = lab.join()
    lab.to_rating(pid)
    locks = runtime.ParticipantLocks()

    def plan_in_request(participant_id: str) -> None:
        assert lab.step(participant_id, ahead=True) is not None  # the same item, stored first

    hold = _hold_then(lab, locks, plan_in_request)
    assert lab.prepare(pid, hold) is False
    assert _items(lab, pid) == 2  # stored once


def test_nothing_is_prepared_for_a_learning_participant(make_lab) -> None:  # noqa: ANN001
    lab = make_lab(n_queries=2, n_ratings=1)
    pid = lab.join()
    lab.settle(pid)
    assert lab.prepare(pid) is None
    assert _items(lab, pid) == 0


# --- Turn: one parsed configuration, pending and apply ---------------------------------------


def test_a_turn_applies_what_it_computed_with_its_own_configuration(make_lab) -> None:  # noqa: ANN001
    lab = make_lab(n_queries=2, n_ratings=0)
    pid = lab.join()
    with lab.sessions() as session:
        participant = session.get_one(Participant, pid)
        t = turn.Turn.of(session, participant, lab.resources)
        assert t.config.n_queries == 2 and t.config.samples == 40
        work = t.pending()
        assert work.iteration == 0 and work.config == t.config
        t.apply(turn.steps.compute(work=work, resources=lab.resources))
        session.commit()
        assert t.pending() is None  # the first query waits for its answers
        assert t.pending(ahead=True) is None  # learning: no rating item ahead
