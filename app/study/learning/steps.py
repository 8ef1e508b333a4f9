"""The numerical steps of the state machine, split so no transaction is open while computing.

``pending_work`` reads (inside a transaction) what the participant's next step still needs:
the posterior update and next selection after a completed query (after the last one, the
update and the participant's model evidence, ``evidence``), or the planning of a rating item.
``compute`` does the numerical work on plain, typed data (``UpdateWork``, ``RatingWork``: no
ORM object crosses it, so it can run in another process); ``apply`` stores its ``Result``
idempotently (a second, identical application changes nothing). The order they run in, and
the locks around them, is ``turn.py``'s.
"""

from __future__ import annotations

import logging
import secrets
import time
from dataclasses import dataclass, fields

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.core.stopping import alpha_sd_max
from app.study import faults, seeds
from app.study.config import StudyConfig, participant_config
from app.study.learning import evidence, snapshots
from app.study.learning import posterior as post
from app.study.learning.evidence import EvidenceRow
from app.study.learning.runtime import LearningRuntime
from app.study.learning.snapshots import SnapshotRow
from app.study.models import (
    Participant,
    PosteriorSnapshot,
    QuerySelection,
    RatingItem,
    ShownSubquery,
    utcnow,
)
from app.worlds.base import QueryDb
from app.worlds.registry import world_of_database

log = logging.getLogger(__name__)


@dataclass
class SelectionRow:
    """The stored columns of a QuerySelection (held equal to the table by a test)."""

    query_index: int
    db_query: int
    acquisition: str
    score: float | None
    rank: int | None
    seconds: float

    def columns(self) -> dict:
        """The column values, for ``QuerySelection(**row.columns())``."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass
class RatingItemRow:
    """The stored columns of a planned RatingItem (held equal to the table by a test)."""

    item_index: int
    db_query: int
    demo_clip: dict
    clips: list
    variants: dict
    seconds: float
    planning: dict | None = None

    def columns(self) -> dict:
        """The column values, for ``RatingItem(**row.columns())``."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass
class UpdateWork:
    """What the update after ``iteration`` answered queries needs, read in one transaction."""

    participant_id: str
    seed: int
    config: StudyConfig
    iteration: int
    answered: list[post.AnsweredQuery]
    previous: SnapshotRow | None  # the snapshot at iteration - 1
    current: SnapshotRow | None  # the snapshot at iteration, if already stored
    exclude: list[int]


@dataclass
class RatingWork:
    """What planning rating item ``item_index`` needs."""

    participant_id: str
    seed: int
    config: StudyConfig
    item_index: int
    final: SnapshotRow  # the snapshot after the last query
    exclude: list[int]


@dataclass
class Result:
    """Rows to store: a snapshot, a selection, a rating item (any may be None); ``stop``:
    the stopping rule ended the learning phase after ``iteration`` queries, and why."""

    snapshot: SnapshotRow | None = None
    selection: SelectionRow | None = None
    rating_item: RatingItemRow | None = None
    iteration: int | None = None
    evidence: EvidenceRow | None = None  # when the learning phase ends: the model evidence
    stop: str | None = None


def work_key(work: UpdateWork | RatingWork) -> tuple:
    """What names a step of a participant: its kind, the participant and the iteration (an
    update) or the item (a rating item); the same work of a later request has the same key."""
    if isinstance(work, RatingWork):
        return ("rating", work.participant_id, work.item_index)
    return ("update", work.participant_id, work.iteration)


def snapshot_row(
    *, session: Session, participant_id: str, iteration: int
) -> PosteriorSnapshot | None:
    """Return the stored posterior snapshot after ``iteration`` queries, or None."""
    return snapshots.get(session=session, participant_id=participant_id, iteration=iteration)


def answered_queries(
    *, session: Session, participant_id: str, s: int, seed: int | None = None
) -> list[post.AnsweredQuery]:
    """Return the participant's fully answered queries in order (``seed``: the participant's,
    which says how a query continued after "about the same"; needed only for such answers)."""
    rows = session.scalars(
        select(ShownSubquery)
        .where(ShownSubquery.participant_id == participant_id)
        .order_by(ShownSubquery.query_index, ShownSubquery.subquery)
    ).all()
    by_query: dict[int, list[ShownSubquery]] = {}
    for row in rows:
        by_query.setdefault(row.query_index, []).append(row)
    out = []
    for q in range(len(by_query)):
        subs = by_query.get(q, [])
        if len(subs) < s or any(r.choice is None for r in subs):
            break
        choices = [r.choice for r in subs]
        continued = None
        if seeds.SAME in choices:
            if seed is None:
                raise ValueError('answers "about the same" need the participant\'s seed')
            continued = [seeds.continued_option(seed, q, r.subquery, r.choice) for r in subs]
        out.append(post.AnsweredQuery(subs[0].db_query, choices, continued))
    return out


def selections(*, session: Session, participant_id: str) -> list[QuerySelection]:
    """Return the participant's query selections in order."""
    stmt = select(QuerySelection).where(QuerySelection.participant_id == participant_id)
    return list(session.scalars(stmt.order_by(QuerySelection.query_index)))


def learning_length(participant: Participant, config: StudyConfig) -> int:
    """The queries of the participant's learning phase: those it ended with (the stopping
    rule may end it early), or the study's N while it lasts."""
    return participant.learning_queries or config.n_queries


def exclude_of(config: StudyConfig, chosen: list[int]) -> list[int]:
    return sorted({*chosen, config.practice_query, config.example_query})


def pending_work(
    *,
    session: Session,
    participant: Participant,
    ahead: bool = False,
    config: StudyConfig | None = None,
) -> UpdateWork | RatingWork | None:
    """Return the numerical work the participant's next step still needs, or None.

    ``ahead``: instead, the rating item after the one the participant is rating now, if it
    is still to be planned (prepared in the background while they rate, see
    ``app.study.session.background``); it is the same item, bit for bit, as one planned when needed.
    ``config``: the participant's, parsed once per turn (default: parsed here).
    """
    config = config if config is not None else participant_config(participant)
    pid = participant.id
    if ahead:
        return _rating_work(session, participant, config, ahead=True)
    if participant.phase == "learning":
        answered = answered_queries(
            session=session, participant_id=pid, s=config.subqueries, seed=participant.seed
        )
        n, chosen = len(answered), selections(session=session, participant_id=pid)
        if n < config.n_queries and len(chosen) > n:
            return None
        previous = snapshot_row(session=session, participant_id=pid, iteration=n - 1)
        current = snapshot_row(session=session, participant_id=pid, iteration=n)
        exclude = exclude_of(config, [c.db_query for c in chosen])
        return UpdateWork(
            pid,
            participant.seed,
            config,
            n,
            answered,
            snapshots.row_of(previous),
            snapshots.row_of(current),
            exclude,
        )
    return _rating_work(session, participant, config, ahead=False)


def _rating_work(
    session: Session, participant: Participant, config: StudyConfig, *, ahead: bool
) -> RatingWork | None:
    """The next rating item to plan: with none waiting for the participant (``ahead``
    False), or with exactly one waiting (``ahead`` True)."""
    if participant.phase != "rating":
        return None
    pid = participant.id
    done = session.scalars(
        select(RatingItem).where(RatingItem.participant_id == pid).order_by(RatingItem.item_index)
    ).all()
    rated = sum(1 for item in done if item.answered_at is not None)
    if len(done) >= config.n_ratings or len(done) - rated != (1 if ahead else 0):
        return None
    last = learning_length(participant, config)
    final = snapshot_row(session=session, participant_id=pid, iteration=last)
    chosen = [c.db_query for c in selections(session=session, participant_id=pid)]
    exclude = exclude_of(config, chosen + [item.db_query for item in done])
    return RatingWork(pid, participant.seed, config, len(done), snapshots.row_of(final), exclude)


def compute(*, work: UpdateWork | RatingWork, resources: LearningRuntime) -> Result:
    """Do the numerical work (no database access); rating items are planned through
    ``resources.plan`` (a planner process, or this thread)."""
    if isinstance(work, RatingWork):
        return Result(rating_item=resources.plan(plan_rating_item, work))
    return resources.learn(compute_update, work)


def compute_update(work: UpdateWork, resources: LearningRuntime) -> Result:
    """An answer's numerical work: the posterior update (unless its snapshot is stored) and
    the next query's selection, or the end of the learning phase — after the last query or
    by the stopping rule (``config.stopping()``, :mod:`app.core.stopping`: the α sd of the
    posterior, then the selection's score of the best query; a query found worth too little
    is not stored) — with the model evidence. A pure function of ``work``, run in a learning
    process (``LearningRuntime.learn``) or in the request's thread."""
    config, spec = work.config, work.config.model_spec()
    db = resources.query_db(config)
    snapshot, prior = work.current, post.study_prior(spec, config.prior, config.prior_bound)
    jumps = config.mode_jumps == "yes"
    if snapshot is None:
        if work.previous is not None and work.previous.state["seen"] == work.iteration - 1:
            state = snapshots.decode_state(work.previous)
            smc, posterior = post.advance(spec, db, state, work.answered, prior, mode_jumps=jumps)
        else:  # first update, or a snapshot lost in a crash: rebuild from the answers
            smc, posterior = post.recompute(
                spec, db, work.seed, config.samples, work.answered, prior, mode_jumps=jumps
            )
        snapshot = snapshots.encode(smc, posterior, work.iteration)
    result = Result(snapshot=snapshot if work.current is None else None, iteration=work.iteration)
    rule = config.stopping()
    if work.iteration >= config.n_queries:  # the learning phase ends: the model evidence
        result.evidence = final_evidence(work, snapshot, db)
    if work.iteration < config.n_queries:
        t0 = time.perf_counter()
        samples, weights = snapshots.samples_of(snapshot)
        if rule is not None:
            sd = alpha_sd_max(samples.astype(float), weights, spec)
            result.stop = rule.alpha_reason(work.iteration, sd)
            if result.stop is not None:
                result.evidence = final_evidence(work, snapshot, db)
                return result
        rng = seeds.participant_rng(work.seed, seeds.PURPOSE_SELECT, work.iteration)
        choice = resources.select(  # the prior (iteration 0) is shared: scored once
            config,
            samples.astype(float),
            weights,
            exclude=work.exclude,
            rng=rng,
            shared=work.iteration == 0,
        )
        faults.point("select:during")
        if rule is not None:
            result.stop = rule.information_reason(work.iteration, choice.score)
            if result.stop is not None:
                result.evidence = final_evidence(work, snapshot, db)
                return result
        score = choice.score if np.isfinite(choice.score) else None
        result.selection = SelectionRow(
            query_index=work.iteration,
            db_query=choice.index,
            acquisition=config.acquisition,
            score=score,
            rank=None if config.acquisition == "random" else getattr(choice, "rank", 0),
            seconds=time.perf_counter() - t0,
        )
    return result


def final_evidence(work: UpdateWork, final: SnapshotRow, db: QueryDb) -> EvidenceRow | None:
    """The participant's model evidence after their last query (``evidence.compute_evidence``),
    or None (logged) if it fails: the participant goes on, and the evidence is computed when
    first viewed (``app.study.research.evidence``)."""
    try:
        return evidence.compute_evidence(work.config, work.seed, work.answered, final, db)
    except Exception:  # noqa: BLE001 - never holds the participant up; computed when viewed
        log.exception("model evidence of participant %s failed", work.participant_id)
        return None


# The stream of a participant's rating-mode order (``rating_modes``): an index no rating item
# has (items are < 100), so the item's own draws are those of a study showing every mode.
RATING_MODES_STREAM = 1_000_000


def rating_item_modes(config: StudyConfig, seed: int, item_index: int) -> list[int] | None:
    """The 0-based modes whose clips rating item ``item_index`` shows, or None for all k.

    With ``rating_modes`` r (0 < r < k) a participant's modes are put in an order drawn from
    their seed, once; item i takes the r modes after the (i r)-th of it, cyclically, so every
    mode comes up equally often over their items. Returned in mode order.
    """
    k, r = config.modes, config.rating_modes
    if r in (0, k):
        return None
    order = seeds.participant_rng(seed, seeds.PURPOSE_RATING, RATING_MODES_STREAM).permutation(k)
    return sorted(int(order[(item_index * r + t) % k]) for t in range(r))


def plan_rating_item(work: RatingWork, resources: LearningRuntime) -> RatingItemRow:
    """The stored form of rating item ``work.item_index``: a q0 demo and the planned
    continuations of its validation weights (the database's world's ``plan_rating_item`` on the
    posterior-scale ŵ_j; driving: ``app.driving.rating.plan_rating_item``, ŵ_j and its
    perturbation for each of the item's modes, and a random one, the paper's five for k = 2,
    every clip checked and repaired), shuffled, with opaque clip ids and the record of what
    planning did."""
    config, spec = work.config, work.config.model_spec()
    db = resources.query_db(config)
    t0 = time.perf_counter()
    w_hat = post.mean_reward_weights(spec, work.final)  # the world scales it (driving: unit)
    rng = seeds.participant_rng(work.seed, seeds.PURPOSE_RATING, work.item_index)
    modes = rating_item_modes(config, work.seed, work.item_index)
    allowed = np.setdiff1d(np.arange(len(db)), work.exclude)
    item = world_of_database(db).plan_rating_item(
        db, list(w_hat), rng, allowed=allowed, modes=modes, restarts=config.planner_restarts
    )
    q, weights, plans = item.db_query, item.weights, item.plans
    names = list(weights)
    clips, variants = [], {}
    for i in rng.permutation(len(names)):
        name = names[int(i)]
        plan = plans[name]
        clip_id = rng.bytes(6).hex()
        clips.append({"id": clip_id, **plan.clip()})
        variants[clip_id] = {"variant": name, "w": [float(x) for x in weights[name]]}
    return RatingItemRow(
        item_index=work.item_index,
        db_query=q,
        demo_clip=resources.clip(config, q, 0),
        clips=clips,
        variants=variants,
        seconds=time.perf_counter() - t0,
        planning=item.record,
    )


def apply(
    *,
    session: Session,
    participant: Participant,
    result: Result,
    config: StudyConfig | None = None,
) -> None:
    """Store computed rows unless already stored, and move the phase on when learning ends."""
    pid = participant.id
    config = config if config is not None else participant_config(participant)
    if result.snapshot is not None and not snapshot_row(
        session=session, participant_id=pid, iteration=result.snapshot.iteration
    ):
        session.add(PosteriorSnapshot(participant_id=pid, **result.snapshot.columns()))
    if result.selection is not None:
        _store_selection(session, participant, config, result.selection)
    if result.evidence is not None:
        evidence.store(session=session, participant_id=pid, row=result.evidence)
    if result.rating_item is not None:
        exists = session.scalars(
            select(RatingItem.id).where(
                RatingItem.participant_id == pid,
                RatingItem.item_index == result.rating_item.item_index,
            )
        ).first()
        if exists is None:
            session.add(RatingItem(participant_id=pid, **result.rating_item.columns()))
    ended = (result.iteration or 0) >= config.n_queries or result.stop is not None
    if participant.phase == "learning" and ended:
        participant.learning_queries, participant.learning_stop = result.iteration, result.stop
        if config.n_ratings:
            participant.phase = "rating"
        else:
            finish(participant, config)
    session.flush()


def finish(participant: Participant, config: StudyConfig) -> None:
    """Move the participant to ``done`` and give them their completion code."""
    participant.phase = "done"
    participant.finished_at = utcnow()
    participant.completion_code = config.completion_code or secrets.token_hex(4).upper()


def _store_selection(
    session: Session, participant: Participant, config: StudyConfig, sel: SelectionRow
) -> None:
    stmt = select(QuerySelection.id).where(
        QuerySelection.participant_id == participant.id,
        QuerySelection.query_index == sel.query_index,
    )
    if session.scalars(stmt).first() is not None:
        return
    faults.point("posterior:after_store")  # the snapshot is flushed (autoflush)
    session.add(QuerySelection(participant_id=participant.id, **sel.columns()))
    session.add(new_subquery(participant, sel.query_index, 1, sel.db_query, 0))


def new_subquery(
    participant: Participant, query_index: int, subquery: int, db_query: int, context: int
) -> ShownSubquery:
    """The row of sub-query ``subquery`` continuing node ``context`` (side drawn from the seed)."""
    rng = seeds.participant_rng(participant.seed, seeds.PURPOSE_SIDE, query_index, subquery)
    return ShownSubquery(
        participant_id=participant.id,
        query_index=query_index,
        subquery=subquery,
        db_query=db_query,
        context_node=context,
        node_a=2 * context + 1,
        node_b=2 * context + 2,
        left=seeds.CHOICES[int(rng.integers(2))],
        shown_at=utcnow(),
    )
