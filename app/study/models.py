"""SQLAlchemy 2 models of a study: studies, participants, what they were shown and answered.

The raw answers (``ShownSubquery.choice``) are the source of truth; ``PosteriorSnapshot`` rows
are a cache that can be recomputed from them and the participant's seed.
"""

from __future__ import annotations

import uuid
from datetime import UTC, datetime

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship
from sqlalchemy.types import TypeDecorator


def utcnow() -> datetime:
    """The current time, timezone-aware UTC."""
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator):
    """``DateTime(timezone=True)`` that always reads back timezone-aware UTC: SQLite stores the
    time without its zone (written in UTC, ``utcnow``) and returns it naive; PostgreSQL keeps
    it. What is stored and the schema are ``DateTime(timezone=True)``'s."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:  # noqa: ARG002
        """The stored time, as UTC if the database returned it without a zone."""
        if value is None or value.tzinfo is not None:
            return value
        return value.replace(tzinfo=UTC)


NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


class Base(DeclarativeBase):
    """Declarative base of every table (named constraints, so SQLite batch migrations work)."""

    metadata = MetaData(naming_convention=NAMING)


class Study(Base):
    """A configured study; ``config`` holds the model, flow and texts (see ``config.py``)."""

    __tablename__ = "studies"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    slug: Mapped[str] = mapped_column(String(64), unique=True)
    name: Mapped[str] = mapped_column(String(200))
    status: Mapped[str] = mapped_column(String(20), default="open")  # draft|open|paused|closed
    config: Mapped[dict] = mapped_column(JSON)
    config_version: Mapped[int] = mapped_column(Integer, default=1)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)

    participants: Mapped[list[Participant]] = relationship(back_populates="study")


class Participant(Base):
    """One person taking a study; ``phase`` is the state of the participant state machine."""

    __tablename__ = "participants"
    __table_args__ = (UniqueConstraint("study_id", "external_id"),)

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=lambda: str(uuid.uuid4()))
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    external_id: Mapped[str | None] = mapped_column(String(200))
    params: Mapped[dict] = mapped_column(JSON, default=dict)
    user_agent: Mapped[str | None] = mapped_column(String(500))
    condition: Mapped[str | None] = mapped_column(String(100))
    config_version: Mapped[int | None] = mapped_column(Integer)  # the study's, when they joined
    simulated: Mapped[bool] = mapped_column(Boolean, default=False)  # a dry-run participant
    # a pilot participant (stored, kept out of analysis and exports unless asked for)
    pilot: Mapped[bool] = mapped_column(Boolean, default=False)
    # an admin's preview (nothing real: never counted, never exported, does not lock the config)
    preview: Mapped[bool] = mapped_column(Boolean, default=False)
    # flags raised on the session (suspicious patterns, stuck): [{"flag", "detail", "at"}]
    flags: Mapped[list] = mapped_column(JSON, default=list)
    # when the participant entered their current step (monitoring: time in step, stuck)
    step_started_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    phase: Mapped[str] = mapped_column(String(20), default="consent")
    seed: Mapped[int] = mapped_column(BigInteger)
    completion_code: Mapped[str | None] = mapped_column(String(100))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow, onupdate=utcnow)
    last_seen_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    consented_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    # when the learning phase ended: the queries answered, and why it ended before the study's
    # N (the stopping rule's reason, app.core.stopping.REASONS) or None (it ran to N)
    learning_queries: Mapped[int | None] = mapped_column(Integer)
    learning_stop: Mapped[str | None] = mapped_column(String(20))

    study: Mapped[Study] = relationship(back_populates="participants")


class ParticipantToken(Base):
    """A bearer token of a participant, stored only as its SHA-256 hex digest."""

    __tablename__ = "participant_tokens"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    participant_id: Mapped[str] = mapped_column(
        ForeignKey("participants.id", ondelete="CASCADE"), index=True
    )
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class QuerySelection(Base):
    """The database query chosen as a participant's ``query_index``-th hierarchical query."""

    __tablename__ = "query_selections"
    __table_args__ = (UniqueConstraint("participant_id", "query_index"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    participant_id: Mapped[str] = mapped_column(
        ForeignKey("participants.id", ondelete="CASCADE"), index=True
    )
    query_index: Mapped[int] = mapped_column(Integer)
    db_query: Mapped[int] = mapped_column(Integer)
    acquisition: Mapped[str] = mapped_column(String(20))
    score: Mapped[float | None] = mapped_column(Float)
    # the chosen query's place among the allowed ones by score (0 = best; the first query is
    # drawn from the first_query_pool best); None for random selection
    rank: Mapped[int | None] = mapped_column(Integer)
    seconds: Mapped[float] = mapped_column(Float, default=0.0)
    selected_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class ShownSubquery(Base):
    """One A/B sub-query as shown to a participant, and its answer once given."""

    __tablename__ = "shown_subqueries"
    __table_args__ = (UniqueConstraint("participant_id", "query_index", "subquery"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    participant_id: Mapped[str] = mapped_column(
        ForeignKey("participants.id", ondelete="CASCADE"), index=True
    )
    query_index: Mapped[int] = mapped_column(Integer)
    subquery: Mapped[int] = mapped_column(Integer)
    db_query: Mapped[int] = mapped_column(Integer)
    context_node: Mapped[int] = mapped_column(Integer)
    node_a: Mapped[int] = mapped_column(Integer)
    node_b: Mapped[int] = mapped_column(Integer)
    left: Mapped[str] = mapped_column(String(1))
    shown_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    answered_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    choice: Mapped[str | None] = mapped_column(String(1))
    rt_ms: Mapped[int | None] = mapped_column(Integer)
    replays: Mapped[int | None] = mapped_column(Integer)
    events: Mapped[list | None] = mapped_column(JSON)


class PosteriorSnapshot(Base):
    """The posterior after ``iteration`` answered queries (0 = the prior), with sampler state.

    ``samples`` (M×P float32) and ``weights`` (M float64) are raw little-endian bytes;
    ``state_arrays`` is an ``.npz`` of the SMC's float64 particles, log-weights and
    log-likelihoods, ``state`` the rest of the sampler state (scale, seen, RNG) as JSON.
    """

    __tablename__ = "posterior_snapshots"
    __table_args__ = (UniqueConstraint("participant_id", "iteration"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    participant_id: Mapped[str] = mapped_column(
        ForeignKey("participants.id", ondelete="CASCADE"), index=True
    )
    iteration: Mapped[int] = mapped_column(Integer)
    n_samples: Mapped[int] = mapped_column(Integer)
    n_params: Mapped[int] = mapped_column(Integer)
    samples: Mapped[bytes] = mapped_column(LargeBinary)
    weights: Mapped[bytes] = mapped_column(LargeBinary)
    state_arrays: Mapped[bytes] = mapped_column(LargeBinary)
    state: Mapped[dict] = mapped_column(JSON)
    diagnostics: Mapped[dict] = mapped_column(JSON)
    seconds: Mapped[float] = mapped_column(Float)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class RatingItem(Base):
    """One validation question: a q0 demo and planned continuations, in the order shown.

    ``clips`` is the list of continuation clips with their opaque ``id``; ``variants`` maps
    each opaque id to ``{"variant": name, "w": [...]}`` and is never sent to the browser;
    ``planning`` is what planning did (``app.driving.rating.plan_rating_item``'s record: the
    checks, vectors redrawn, demos tried, whether every clip passed; None before 0007).
    """

    __tablename__ = "rating_items"
    __table_args__ = (UniqueConstraint("participant_id", "item_index"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    participant_id: Mapped[str] = mapped_column(
        ForeignKey("participants.id", ondelete="CASCADE"), index=True
    )
    item_index: Mapped[int] = mapped_column(Integer)
    db_query: Mapped[int] = mapped_column(Integer)
    demo_clip: Mapped[dict] = mapped_column(JSON)
    clips: Mapped[list] = mapped_column(JSON)
    variants: Mapped[dict] = mapped_column(JSON)
    seconds: Mapped[float] = mapped_column(Float, default=0.0)
    planning: Mapped[dict | None] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    answered_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    rt_ms: Mapped[int | None] = mapped_column(Integer)
    events: Mapped[list | None] = mapped_column(JSON)  # focus/blur/visibility, plays, watch times

    ratings: Mapped[list[Rating]] = relationship(back_populates="item", order_by="Rating.id")


class Rating(Base):
    """The 1-7 rating of one clip of a rating item (``variant`` copied for exports)."""

    __tablename__ = "ratings"
    __table_args__ = (UniqueConstraint("item_id", "clip_id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    item_id: Mapped[int] = mapped_column(ForeignKey("rating_items.id", ondelete="CASCADE"))
    clip_id: Mapped[str] = mapped_column(String(40))
    variant: Mapped[str] = mapped_column(String(40))
    value: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)

    item: Mapped[RatingItem] = relationship(back_populates="ratings")


class PracticeAnswer(Base):
    """The answer to the practice sub-query (stored, never used for learning)."""

    __tablename__ = "practice_answers"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    participant_id: Mapped[str] = mapped_column(
        ForeignKey("participants.id", ondelete="CASCADE"), unique=True
    )
    db_query: Mapped[int] = mapped_column(Integer)
    left: Mapped[str] = mapped_column(String(1))
    choice: Mapped[str] = mapped_column(String(1))
    rt_ms: Mapped[int] = mapped_column(Integer)
    events: Mapped[list | None] = mapped_column(JSON)  # focus/blur/visibility, plays, watch times
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class DryRunJob(Base):
    """A dry run started from the admin API or the dashboard: stored, so any server process can
    report it and one that dies leaves it marked failed (its heartbeat stops)."""

    __tablename__ = "dry_run_jobs"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    slug: Mapped[str] = mapped_column(String(80))
    n: Mapped[int] = mapped_column(Integer)
    user: Mapped[str] = mapped_column(String(20))
    queries: Mapped[int | None] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(12), default="running")  # running, done, failed
    done: Mapped[int] = mapped_column(Integer, default=0)
    result: Mapped[dict | None] = mapped_column(JSON)
    error: Mapped[str | None] = mapped_column(Text)
    server: Mapped[str] = mapped_column(String(120))  # host:pid of the process running it
    started_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    heartbeat_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime())


class StudyConfigVersion(Base):
    """Every configuration a study has had: ``version`` is the study's ``config_version``,
    ``changed`` the settings that differ from the version before (texts may change after the
    study started; settings that affect learning may not)."""

    __tablename__ = "study_config_versions"
    __table_args__ = (UniqueConstraint("study_id", "version"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    version: Mapped[int] = mapped_column(Integer)
    config: Mapped[dict] = mapped_column(JSON)
    changed: Mapped[list] = mapped_column(JSON, default=list)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class Exclusion(Base):
    """A participant excluded from a study's analysis and exports, and why (``rule`` is
    ``manual`` or the rule that excluded them, e.g. ``attention_check``, ``timed_out``)."""

    __tablename__ = "exclusions"
    __table_args__ = (UniqueConstraint("participant_id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    participant_id: Mapped[str] = mapped_column(ForeignKey("participants.id", ondelete="CASCADE"))
    rule: Mapped[str] = mapped_column(String(40))
    reason: Mapped[str] = mapped_column(Text)
    created_by: Mapped[str] = mapped_column(String(40), default="admin")
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class CheckAnswer(Base):
    """The answer to an attention check (placed among the queries) or a comprehension
    question (after the instructions); never used for learning."""

    __tablename__ = "check_answers"
    __table_args__ = (UniqueConstraint("participant_id", "kind", "check_index"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    participant_id: Mapped[str] = mapped_column(
        ForeignKey("participants.id", ondelete="CASCADE"), index=True
    )
    kind: Mapped[str] = mapped_column(String(20))  # attention | comprehension
    check_index: Mapped[int] = mapped_column(Integer)
    after_query: Mapped[int | None] = mapped_column(Integer)  # attention: answered queries before
    db_query: Mapped[int | None] = mapped_column(Integer)
    shown: Mapped[dict] = mapped_column(JSON, default=dict)  # what was shown (nodes, left, options)
    expected: Mapped[str] = mapped_column(String(40))
    answer: Mapped[str | None] = mapped_column(String(40))
    passed: Mapped[bool | None] = mapped_column(Boolean)
    rt_ms: Mapped[int | None] = mapped_column(Integer)
    events: Mapped[list | None] = mapped_column(JSON)
    shown_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    answered_at: Mapped[datetime | None] = mapped_column(UTCDateTime())


class ParticipantEvidence(Base):
    """A participant's model evidence once their learning phase ended (issue 29): the log
    marginal likelihood (nats) of their answers under the study's model and under the two
    alternatives of ``app.core.evidence`` (one mode; k modes without switching), over the
    first ``iteration`` queries. ``source`` says where the study model's figure came from:
    ``sampler`` (the live SMC's estimate, stored in its final snapshot) or ``replay`` (an SMC
    run again from the stored answers and the participant's seed)."""

    __tablename__ = "participant_evidence"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    participant_id: Mapped[str] = mapped_column(
        ForeignKey("participants.id", ondelete="CASCADE"), unique=True
    )
    iteration: Mapped[int] = mapped_column(Integer)
    log_evidence: Mapped[float] = mapped_column(Float)
    log_evidence_one_mode: Mapped[float] = mapped_column(Float)
    log_evidence_no_switch: Mapped[float] = mapped_column(Float)
    source: Mapped[str] = mapped_column(String(20))
    samples: Mapped[int] = mapped_column(Integer)
    seconds: Mapped[float] = mapped_column(Float)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class WorkerHeartbeat(Base):
    """A server process's or worker's last sign of life, for the monitoring page: ``role`` is
    ``server``, ``planner`` or ``selection``; one row per (server, role)."""

    __tablename__ = "worker_heartbeats"
    __table_args__ = (UniqueConstraint("server", "role"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    server: Mapped[str] = mapped_column(String(120))  # host:pid
    role: Mapped[str] = mapped_column(String(20))
    alive_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    queue_length: Mapped[int] = mapped_column(Integer, default=0)
    last_item_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    detail: Mapped[dict] = mapped_column(JSON, default=dict)


class ServerError(Base):
    """A request that failed with a server error (5xx), counted on the monitoring page."""

    __tablename__ = "server_errors"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study_slug: Mapped[str | None] = mapped_column(String(80), index=True)
    path: Mapped[str] = mapped_column(String(500))
    status: Mapped[int] = mapped_column(Integer)
    detail: Mapped[str] = mapped_column(Text, default="")
    at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
