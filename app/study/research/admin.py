"""Researcher services: create, edit, open/pause/close studies; inspect and delete participants.

A study's configuration can be edited only while no real participant has consented (simulated
dry-run, pilot and preview participants do not lock it); after that only the settings that do
not affect learning (``EDITABLE_AFTER_START``: the texts, the public title, the target size,
the quotas and the time limit) may change. Every create, clone and edit stores the whole
configuration as a ``StudyConfigVersion`` (with the keys it changed) and increments
``config_version``; each participant stores the version it joined with.
"""

from __future__ import annotations

import re
import stat
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.core.priors import GaussianPrior
from app.study.cohort import (
    ACTIVE_WINDOW,
    is_completed,
    is_excluded_clause,
    kind_clause,
    kind_of,
)
from app.study.config import (
    AUTO_PRACTICE,
    CONFIG_VERSION,
    EDITABLE,
    PUBLIC_TITLE,
    SETTINGS,
    StudyConfig,
    config_of,
    field_error,
)
from app.study.errors import (
    BadInputError,
    ConflictError,
    FieldError,
    InvalidFieldsError,
    NotFoundError,
    StudyError,
)
from app.study.learning import snapshot_row, snapshots
from app.study.learning.runtime import LearningRuntime, QueryDbPolicy
from app.study.models import (
    Participant,
    PosteriorSnapshot,
    Study,
    StudyConfigVersion,
    utcnow,
)
from app.study.session.checks import check_query_db as check_attention_db
from app.study.session.participants import get_participant_or_raise
from app.study.session.recruitment import new_pilot_key
from app.study.studies import get_or_raise
from app.worlds.registry import practice_query, world_block

SLUG_RE = re.compile(r"^[a-z0-9][a-z0-9_-]{0,63}$")
ACTIONS = {"open": "open", "pause": "paused", "close": "closed"}
_DONE = {"open": "opened", "pause": "paused", "close": "closed"}
# The status each action may start from: a draft (only pilot and preview participants, no
# public link) is opened, never paused or closed; a closed study stays closed.
ALLOWED_FROM = {
    "open": ("draft", "paused"),
    "pause": ("open",),
    "close": ("open", "paused"),
}
STATES = (
    "started",
    "in_progress",
    "completed",
    "declined",
    "screened_out",
    "timed_out",
    "abandoned",
)
DEFAULT_PRIOR_MIN_QUERIES = 50
# Settings that do not affect learning: they may change after participants started (a typo in
# a text, a larger target); every change is a new StudyConfigVersion.
# (the "texts" and "recruitment" groups: texts, public_title, target_size, quota, max_minutes,
# stuck_minutes, ...)
EDITABLE_AFTER_START = tuple(
    name for name, s in SETTINGS.items() if s.group in ("texts", "recruitment")
)
CONDITION_KEYS_AFTER_START = tuple(k for k in EDITABLE_AFTER_START if SETTINGS[k].override)


@dataclass
class StudySummary:
    """A study with its participant counts by state, real and simulated apart."""

    study: Study
    counts: dict[str, dict[str, int]] = field(default_factory=dict)


def participant_state(participant: Participant) -> str:
    """started, in_progress, completed, declined, screened_out, timed_out or abandoned (not
    seen for 30 min)."""
    if participant.phase == "done":
        return "completed"
    if participant.phase == "declined":
        return "declined"
    if participant.phase in ("screened_out", "timed_out"):
        return participant.phase  # ended early (kept, excluded by default)
    if utcnow() - participant.last_seen_at > ACTIVE_WINDOW:
        return "abandoned"
    return "in_progress" if participant.phase in ("learning", "rating") else "started"


def counts(*, session: Session, study: Study) -> dict[str, dict[str, int]]:
    """Participants of ``study`` by state, as ``{"real": {...}, "simulated": {...}, "pilot":
    {...}}`` (preview participants are never counted). ``completed`` is
    ``cohort.is_completed``'s (finished, not excluded); ``completed_excluded`` counts the
    finished participants who are excluded."""
    states = (*STATES, "completed_excluded")
    out = {kind: dict.fromkeys(("total", *states), 0) for kind in ("real", "simulated", "pilot")}
    stmt = select(Participant, is_excluded_clause()).where(Participant.study_id == study.id)
    for participant, excluded in session.execute(stmt):
        kind = kind_of(participant)
        if kind == "preview":
            continue
        bucket = out[kind]
        state = participant_state(participant)
        if state == "completed" and not is_completed(participant, excluded=bool(excluded)):
            state = "completed_excluded"
        bucket[state] += 1
        bucket["total"] += 1
    return out


def list_studies(*, session: Session) -> list[StudySummary]:
    """Return every study (any status) with its participant counts, oldest first."""
    rows = session.scalars(select(Study).order_by(Study.id))
    return [StudySummary(s, counts(session=session, study=s)) for s in rows]


def has_started(*, session: Session, study: Study) -> bool:
    """Whether a real participant (not simulated, pilot or preview) consented to ``study``."""
    stmt = select(func.count()).where(
        Participant.study_id == study.id,
        kind_clause("real"),
        Participant.consented_at.is_not(None),
    )
    return bool(session.scalar(stmt))


MAX_QUERY_DB_PATH = 1024  # characters; PATH_MAX is 4096 bytes, a real path is far shorter


def check_query_db_file(path: str, policy: QueryDbPolicy) -> None:
    """Raise BadInputError unless ``path`` is a regular file inside the allowed folders and
    small enough to load.

    Checked with ``stat`` only, never by opening: a FIFO or a device would block the request
    (and the resources lock) in ``open``; an over-long name is an ``OSError``, not a 500.
    """
    shown = path if len(path) <= 200 else path[:200] + "…"
    if not path or len(path) > MAX_QUERY_DB_PATH:
        raise BadInputError(
            f"query_db: the path must be 1 to {MAX_QUERY_DB_PATH} characters", field="query_db"
        )
    try:
        resolved = Path(path).resolve()  # symlinks and ".." cannot escape the folder
        inside = policy.dirs is None or any(resolved.is_relative_to(d) for d in policy.dirs)
        if not inside:  # before stat: say nothing about files outside the folder
            allowed = ", ".join(str(d) for d in policy.dirs)
            raise BadInputError(
                f"query_db: {shown} is outside the data folder ({allowed})", field="query_db"
            )
        info = resolved.stat()
    except FileNotFoundError as exc:
        raise BadInputError(f"query_db: no query database at {shown}", field="query_db") from exc
    except (OSError, ValueError) as exc:  # name too long, not a folder, NUL character, ...
        reason = getattr(exc, "strerror", None) or str(exc)
        raise BadInputError(f"query_db: cannot use {shown}: {reason}", field="query_db") from exc
    if not stat.S_ISREG(info.st_mode):
        raise BadInputError(f"query_db: {shown} is not a regular file", field="query_db")
    if policy.max_bytes is not None and info.st_size > policy.max_bytes:
        raise BadInputError(
            f"query_db: {shown} is {info.st_size} bytes, above the limit of {policy.max_bytes}",
            field="query_db",
        )


def _checked_config(
    *,
    session: Session,
    data: dict,
    resources: LearningRuntime,
    errors: list[FieldError] | tuple[FieldError, ...] = (),
) -> StudyConfig:
    """The checked configuration of ``data``, or InvalidFieldsError listing every problem
    (``errors``: those already found in the other inputs, e.g. the slug)."""
    unknown = set(data) - set(EDITABLE)
    if unknown:
        raise BadInputError(f"unknown configuration keys: {', '.join(sorted(unknown))}")
    config = StudyConfig(**data)
    found = list(errors)
    try:
        config.validate()
    except InvalidFieldsError as exc:
        found += exc.errors
    bad = {e.field for e in found}
    if "query_db" not in bad:
        found += _query_db_errors(config=config, resources=resources, bad=bad)
    if found and all(e.conflict for e in found):  # only e.g. a taken slug: 409, not 422
        raise ConflictError(found[0].problem, field=found[0].field)
    if found:
        raise InvalidFieldsError(found)
    try:
        config.prior = fit_prior(session=session, config=config) if config.prior_from else None
    except BadInputError as exc:
        raise InvalidFieldsError([_field_error_of(exc)]) from exc
    return config


def _field_error_of(exc: StudyError) -> FieldError:
    """A service's error about one field as a FieldError (its "field: " prefix dropped)."""
    field = exc.field or ""
    problem = exc.detail.removeprefix(f"{field}: ") if field else exc.detail
    return field_error(field, problem, conflict=isinstance(exc, ConflictError))


def _query_db_errors(*, config: StudyConfig, resources: LearningRuntime, bad: set[str]) -> list:
    """The problems of the query database and of the settings that must agree with it (the
    database's checksum is recorded in ``config``)."""
    config.query_db_checksum = ""
    try:
        check_query_db_file(config.query_db, resources.query_db_policy)
        db = resources.query_db(config)
    except BadInputError as exc:
        return [_field_error_of(exc)]
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the researcher's input
        return [field_error("query_db", f"cannot read {config.query_db}: {exc}")]
    errors = []
    if "subqueries" not in bad and db.subqueries != config.subqueries:
        problem = f"s = {config.subqueries} but the query database has s = {db.subqueries}"
        errors.append(field_error("subqueries", problem))
    if not bad & {"attention_checks", "n_queries"}:
        try:
            check_attention_db(config, db)  # issue 12: attention checks need a suitable sub-query
        except BadInputError as exc:
            errors.append(_field_error_of(exc))
    if "practice_query" not in bad and config.practice_query == AUTO_PRACTICE:
        skip = [config.example_query] if "example_query" not in bad else []
        config.practice_query = practice_query(db, skip=skip)
    for name in ("practice_query", "example_query"):
        if name not in bad and not 0 <= getattr(config, name) < len(db):
            problem = f"must be a query of the database (0..{len(db) - 1})"
            errors.append(field_error(name, problem))
    if not bad & {"n_queries", "conditions", "practice_query", "example_query"}:
        errors += _n_queries_errors(config, len(db))
    if "public_title" not in bad and config.public_title == PUBLIC_TITLE:  # the default (driving)
        block = world_block(db)
        config.public_title = block["text"].get("public_title") or block["title"]
    config.query_db_checksum = db.checksum
    config.query_db_features = int(db.features.shape[2])  # the world's d (issue 30)
    return errors


def _n_queries_errors(config: StudyConfig, n_db: int) -> list:
    """``n_queries`` (the study's, or a condition's override) above what a database of
    ``n_db`` queries can ask: each participant's queries are distinct and never the practice or
    the example query, so at most ``n_db`` − |{practice, example}|."""
    limit = n_db - len({config.practice_query, config.example_query})
    asked = [(None, config.n_queries)] + [
        (c.get("name"), c["n_queries"]) for c in config.conditions if "n_queries" in c
    ]
    errors = []
    for name, n in asked:
        if n > limit:
            where = "" if name is None else f"condition {name!r}: n_queries = "
            problem = (
                f"{where}{n} is more than the query database can ask: at most {limit} "
                f"(its {n_db} queries less the practice and the example query)"
            )
            errors.append(field_error("n_queries" if name is None else "conditions", problem))
    return errors


def fit_prior(*, session: Session, config: StudyConfig) -> dict:
    """Fit the jump-start Gaussian prior to the final posteriors named by ``prior_from``.

    Each source participant's last snapshot is resampled by its weights (fixed seed, so the
    prior is reproducible) and the pooled samples give ``GaussianPrior.from_samples``. The
    samples are pooled as stored, in the prior's label order (β_{1,1} > … > β_{k,1}, which the
    fitted prior keeps as its support), not in the reported naming (``snapshots.named``),
    whose renamed samples may break that order and be cut off by it.
    """
    spec = config.model_spec()
    sources = _prior_sources(session=session, source=config.prior_from)
    pooled, ids = [], []
    rng = np.random.default_rng(0)
    for participant_id, snapshot in sources:
        if snapshot.n_params != spec.n_params:
            raise BadInputError(
                f"prior_from: participant {participant_id} has {snapshot.n_params} parameters, "
                f"this study's model has {spec.n_params}",
                field="prior_from",
            )
        samples, weights = snapshots.samples_of(snapshot)
        idx = rng.choice(len(weights), size=len(weights), p=weights / weights.sum())
        pooled.append(samples[idx].astype(float))
        ids.append(participant_id)
    prior = GaussianPrior.from_samples(spec, np.concatenate(pooled), bound=config.prior_bound)
    try:
        prior.sample(np.random.default_rng(0), 16)
    except RuntimeError as exc:
        raise BadInputError(f"prior_from: {exc}", field="prior_from") from exc
    return {"mean": prior.mean.tolist(), "cov": prior.cov.tolist(), "participants": ids}


def _prior_sources(*, session: Session, source: dict | list) -> list[tuple[str, PosteriorSnapshot]]:
    if isinstance(source, list):
        stmt = select(Participant).where(Participant.id.in_(source))
        min_queries = 1
    else:
        study = get_or_raise(session=session, slug=source["study"], open_only=False)
        stmt = select(Participant).where(
            Participant.study_id == study.id, Participant.simulated.is_(False)
        )
        min_queries = source.get("min_queries", DEFAULT_PRIOR_MIN_QUERIES)
    found = []
    for participant in session.scalars(stmt.order_by(Participant.created_at)):
        last = session.scalar(
            select(func.max(PosteriorSnapshot.iteration)).where(
                PosteriorSnapshot.participant_id == participant.id
            )
        )
        if last is not None and last >= min_queries:
            row = snapshot_row(session=session, participant_id=participant.id, iteration=last)
            found.append((participant.id, row))
    if isinstance(source, list) and len(found) != len(set(source)):
        raise BadInputError(
            "prior_from: some participants are unknown or answered no query", field="prior_from"
        )
    if not found:
        raise BadInputError(
            f"prior_from: no participant answered >= {min_queries} queries", field="prior_from"
        )
    return found


def create_study(
    *,
    session: Session,
    slug: str,
    name: str,
    config: dict,
    resources: LearningRuntime,
    open_now: bool = False,
) -> Study:
    """Create a draft study (closed to participants until opened) from a config dict; with
    ``open_now``, open it at once (the CLI demo, the tests' factories, the benchmarks: the
    same checks as the API's)."""
    errors = []
    if not SLUG_RE.match(slug):
        errors.append(field_error("slug", "must be 1-64 lowercase letters, digits, '-' or '_'"))
    elif session.scalars(select(Study.id).where(Study.slug == slug)).first() is not None:
        errors.append(field_error("slug", f"a study {slug!r} exists", conflict=True))
    if not isinstance(name, str) or not name.strip():
        errors.append(field_error("name", "must not be empty"))
    checked = _checked_config(session=session, data=config, resources=resources, errors=errors)
    checked.pilot_key = new_pilot_key()
    study = Study(
        slug=slug,
        name=name,
        status="open" if open_now else "draft",
        config=asdict(checked),
        config_version=CONFIG_VERSION,
    )
    session.add(study)
    session.flush()
    _record_version(session=session, study=study, changed=[])
    return study


def _record_version(*, session: Session, study: Study, changed: list[str]) -> None:
    session.add(
        StudyConfigVersion(
            study_id=study.id,
            version=study.config_version,
            config=dict(study.config),
            changed=changed,
        )
    )
    session.flush()


def clone_study(
    *, session: Session, slug: str, new_slug: str, name: str, resources: LearningRuntime
) -> Study:
    """Create a draft copy of study ``slug`` as ``new_slug``: the same configuration (texts,
    conditions), a new pilot key, no participants."""
    source = get_or_raise(session=session, slug=slug, open_only=False)
    config = {k: v for k, v in asdict(config_of(source)).items() if k in EDITABLE}
    return create_study(
        session=session, slug=new_slug, name=name, config=config, resources=resources
    )


def config_versions(*, session: Session, slug: str) -> list[StudyConfigVersion]:
    """Every stored configuration of study ``slug``, oldest first."""
    study = get_or_raise(session=session, slug=slug, open_only=False)
    stmt = (
        select(StudyConfigVersion)
        .where(StudyConfigVersion.study_id == study.id)
        .order_by(StudyConfigVersion.version)
    )
    return list(session.scalars(stmt))


def changed_keys(before: dict, after: dict) -> list[str]:
    """The configuration keys whose values differ, in declaration order."""
    keys = [*SETTINGS, *sorted((set(before) | set(after)) - set(SETTINGS))]
    return [k for k in keys if before.get(k) != after.get(k)]


def _strip(conditions: list, keys: tuple[str, ...]) -> list:
    return [{k: v for k, v in c.items() if k not in keys} for c in conditions]


def locked_changes(before: dict, after: dict) -> list[str]:
    """The changed keys that may not change once a participant started (conditions: unless
    only their quotas changed)."""
    locked = []
    for key in changed_keys(before, after):
        if key in EDITABLE_AFTER_START or not SETTINGS.get(key, SETTINGS["extra"]).editable:
            continue
        if key == "conditions":
            old = _strip(before.get(key) or [], CONDITION_KEYS_AFTER_START)
            if old == _strip(after.get(key) or [], CONDITION_KEYS_AFTER_START):
                continue
        locked.append(key)
    return locked


def update_study(
    *,
    session: Session,
    slug: str,
    resources: LearningRuntime,
    name: str | None = None,
    config: dict | None = None,
) -> Study:
    """Rename a study and/or change its configuration (merged key by key): any setting before
    a real participant started, after that only ``EDITABLE_AFTER_START`` (ConflictError
    naming the locked keys); store the new version."""
    study = get_or_raise(session=session, slug=slug, open_only=False)
    errors = (
        [field_error("name", "must not be empty")] if name is not None and not name.strip() else []
    )
    if errors and not config:
        raise InvalidFieldsError(errors)
    if config:
        old = config_of(study)
        current = {k: v for k, v in asdict(old).items() if k in EDITABLE}
        merged = {**current, **config}
        if has_started(session=session, study=study):
            locked = locked_changes(current, {**current, **_normalised(config)})
            if locked:
                raise ConflictError(
                    "the configuration cannot change after a participant started: "
                    f"{', '.join(locked)} {'is' if len(locked) == 1 else 'are'} locked (only "
                    "the texts, the public title and the recruitment settings may change)",
                    field=locked[0],
                )
        checked = _checked_config(session=session, data=merged, resources=resources, errors=errors)
        checked.pilot_key = old.pilot_key or new_pilot_key()
        checked.extra = old.extra
        before = dict(study.config)
        study.config = asdict(checked)
        study.config_version += 1
        _record_version(session=session, study=study, changed=changed_keys(before, study.config))
        session.execute(  # those who have not consented yet run the new version
            Participant.__table__.update()
            .where(Participant.study_id == study.id, Participant.consented_at.is_(None))
            .values(config_version=study.config_version)
        )
    if name is not None:
        study.name = name
    session.flush()
    return study


def _normalised(config: dict) -> dict:
    """A change as stored: a condition keeps only the keys it sets (the API sends the unset
    overrides as null)."""
    out = dict(config)
    if isinstance(out.get("conditions"), list):
        out["conditions"] = [
            {k: v for k, v in c.items() if v is not None} if isinstance(c, dict) else c
            for c in out["conditions"]
        ]
    return out


def get_for_dry_run(*, session: Session, slug: str) -> Study:
    """Return the study with ``slug`` if a dry run can join it now (open), else raise.

    Simulated participants join like real ones, so a draft, paused or closed study would refuse
    every one of them: the dry run is refused at once instead of failing later.
    """
    study = get_or_raise(session=session, slug=slug, open_only=False)
    if study.status != "open":
        raise ConflictError(f"a dry run needs an open study; {slug!r} is {study.status}")
    return study


def allowed_actions(status: str) -> list[str]:
    """The actions (open, pause, close) a study with ``status`` may take, in that order."""
    return [action for action, sources in ALLOWED_FROM.items() if status in sources]


def set_status(*, session: Session, slug: str, action: str) -> Study:
    """Open, pause or close a study (a draft can only be opened; a closed study stays
    closed)."""
    if action not in ACTIONS:
        raise NotFoundError(f"unknown study action {action!r} (open, pause, close)")
    study = get_or_raise(session=session, slug=slug, open_only=False)
    if study.status == ACTIONS[action]:
        return study
    if study.status not in ALLOWED_FROM[action]:
        allowed = " or ".join(_DONE[a] for a in allowed_actions(study.status))
        can = f"it can only be {allowed}" if allowed else "it stays closed"
        raise ConflictError(f"cannot {action} a study that is {study.status}: {can}")
    study.status = ACTIONS[action]
    session.flush()
    return study


def participant_posterior(
    *, session: Session, participant_id: str, iteration: int | None = None
) -> dict:
    """The posterior samples and weights after ``iteration`` queries (default: the latest), as
    stored, with the parameter names; ``mean`` and ``sd`` of the modes in the one naming the
    product reports (``snapshots.named``) and ``naming_certainty``, its posterior weight."""
    participant = get_participant_or_raise(session=session, participant_id=participant_id)
    if iteration is None:
        iteration = session.scalar(
            select(func.max(PosteriorSnapshot.iteration)).where(
                PosteriorSnapshot.participant_id == participant.id
            )
        )
    row = (
        None
        if iteration is None
        else snapshot_row(session=session, participant_id=participant.id, iteration=iteration)
    )
    if row is None:
        raise NotFoundError(f"participant {participant_id} has no posterior at {iteration}")
    samples, weights = snapshots.samples_of(row)
    spec = config_of(participant.study).for_condition(participant.condition).model_spec()
    named = snapshots.named(row, spec)
    return {
        "participant_id": participant.id,
        "iteration": row.iteration,
        "parameter_names": spec.parameter_names(),
        "samples": samples.astype(float).tolist(),
        "weights": weights.tolist(),
        "mean": named.mean().tolist(),
        "sd": named.sd().tolist(),
        "naming_certainty": named.certainty,
        "diagnostics": row.diagnostics,
        "seconds": row.seconds,
    }
