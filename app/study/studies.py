"""Study services: the study configuration and create / get / list."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from urllib.parse import urlsplit

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.study.errors import BadInputError, NotFoundError
from app.study.models import Participant, Study

CONFIG_VERSION = 1
ACQUISITIONS = ("information", "volume", "random")
CONDITION_OVERRIDES = ("acquisition", "n_queries", "samples")
INT_FIELDS = (
    "modes",
    "subqueries",
    "n_queries",
    "n_ratings",
    "samples",
    "planner_restarts",
    "screen_particles",
    "screen_candidates",
    "first_query_pool",
    "practice_query",
    "example_query",
)
TEXT_FIELDS = ("consent_title", "consent_text", "instructions_text", "declined_text", "query_db")

CONSENT_TEXT = (
    "You are invited to take part in a research study on how people judge driving. You will "
    "watch short animations of a car on a road and say which of two continuations you prefer, "
    "then rate a few more. It takes about 15 minutes. Your answers are stored without your "
    "name; you may stop at any time. Do you agree to take part?"
)
INSTRUCTIONS_TEXT = (
    "Each question first shows what happened so far, then two ways the marked car could "
    "continue, side by side. Watch both to the end (you may replay them), then choose the one "
    "you would rather be driven in. After your choice you see two continuations of it."
)


@dataclass
class StudyConfig:
    """What a study runs: the model (k, s, G), the flow, the sampler and the texts."""

    modes: int = 2
    subqueries: int = 2
    transition_prior: str = "uniform"
    n_queries: int = 10
    n_ratings: int = 3
    acquisition: str = "information"
    samples: int = 1000
    planner_restarts: int = 2
    # Two-stage selection (app.core.acquisition.Screening): every query scored on this many
    # posterior draws, the best screen_candidates rescored on all samples; 0 = score everything.
    screen_particles: int = 128
    screen_candidates: int = 256
    # The first query is drawn (with the participant's seed) among this many best queries
    # under the shared prior, so participants do not all start with the same clip; 1 = the best.
    first_query_pool: int = 16
    query_db: str = "data/queries-s2-n10000-seed0.npz"
    query_db_checksum: str = ""
    practice_query: int = 0
    example_query: int = 1
    consent_title: str = "Consent to take part"
    consent_text: str = CONSENT_TEXT
    instructions_text: str = INSTRUCTIONS_TEXT
    declined_text: str = "Thank you. You chose not to take part; you may close this page."
    completion_code: str | None = None
    redirect_url: str | None = None
    conditions: list = field(default_factory=list)  # [{"name", "acquisition"?, ...}]
    prior_from: dict | list | None = None  # {"study", "min_queries"} or participant ids
    prior: dict | None = None  # the Gaussian fitted from prior_from: {"mean", "cov", ...}
    extra: dict = field(default_factory=dict)

    def validate(self) -> StudyConfig:
        """Raise BadInputError unless every value is usable; return self."""
        check_config(self)
        for condition in self.conditions:
            overrides = {k: v for k, v in condition.items() if k != "name"}
            try:
                check_config(replace(self, conditions=[], **overrides))
            except BadInputError as exc:
                raise BadInputError(f"condition {condition['name']!r}: {exc.detail}") from exc
        return self

    def for_condition(self, name: str | None) -> StudyConfig:
        """This config with the overrides of between-subject condition ``name`` applied."""
        for condition in self.conditions:
            if condition.get("name") == name:
                overrides = {k: v for k, v in condition.items() if k in CONDITION_OVERRIDES}
                return replace(self, **overrides)
        return self

    @classmethod
    def from_json(cls, data: dict) -> StudyConfig:
        """Rebuild a config stored by ``asdict``; unknown keys are kept in ``extra``."""
        known = {k: v for k, v in data.items() if k in cls.__dataclass_fields__}
        if "samples" in data and "screen_particles" not in data:
            known["screen_particles"] = 0  # stored before screening existed: as it ran then
        if "samples" in data and "first_query_pool" not in data:
            known["first_query_pool"] = 1  # stored before the pool existed: the best, as then
        extra = {k: v for k, v in data.items() if k not in cls.__dataclass_fields__}
        config = cls(**known)
        config.extra.update(extra)
        return config


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _check_numbers(config: StudyConfig) -> None:
    for name in INT_FIELDS:
        if not _is_int(getattr(config, name)):
            raise BadInputError(f"{name} must be an integer")
    if config.modes < 1 or config.modes > 6:
        raise BadInputError("modes k must be between 1 and 6")
    if config.subqueries < 1 or config.subqueries > 6:
        raise BadInputError("subqueries s must be between 1 and 6")
    if config.n_queries < 1 or config.n_queries > 1000:
        raise BadInputError("n_queries must be between 1 and 1000")
    if config.n_ratings < 0 or config.n_ratings > 50:
        raise BadInputError("n_ratings must be between 0 and 50")
    if config.samples < 4 or config.samples % 4 or config.samples > 100_000:
        raise BadInputError("samples must be a multiple of 4 between 4 and 100000 (SMC)")
    if config.planner_restarts < 1:
        raise BadInputError("planner_restarts must be >= 1")
    if not 0 <= config.screen_particles <= 100_000:
        raise BadInputError("screen_particles must be between 0 (no screening) and 100000")
    if not 1 <= config.screen_candidates <= 100_000:
        raise BadInputError("screen_candidates must be between 1 and 100000")
    if not 1 <= config.first_query_pool <= 1000:
        raise BadInputError("first_query_pool must be between 1 (the best query) and 1000")
    if config.n_ratings and config.modes != 2:
        raise BadInputError("rating items need k = 2 modes (validation weights of ŵ_1, ŵ_2)")


def _check_transition_prior(config: StudyConfig) -> None:
    from app.core.model import transition_prior

    G = config.transition_prior
    if isinstance(G, str) and G not in ("uniform", "identity", "band"):
        raise BadInputError("transition_prior must be uniform, identity, band or a k×k matrix")
    if not isinstance(G, str):
        ok = isinstance(G, list) and all(
            isinstance(row, list) and all(_is_int(x) or isinstance(x, float) for x in row)
            for row in G
        )
        if not ok or not G:
            raise BadInputError("transition_prior matrix must be a list of rows of numbers")
        if any(len(row) != len(G[0]) for row in G):
            raise BadInputError("transition_prior matrix rows must all have the same length")
    try:
        transition_prior(G, config.modes)
    except ValueError as exc:
        raise BadInputError(f"transition_prior: {exc}") from exc


def _check_texts(config: StudyConfig) -> None:
    for name in TEXT_FIELDS:
        value = getattr(config, name)
        if not isinstance(value, str) or not value.strip():
            raise BadInputError(f"{name} must be a non-empty text")
    for name in ("completion_code", "redirect_url"):
        value = getattr(config, name)
        if value is not None and not isinstance(value, str):
            raise BadInputError(f"{name} must be a text or null")
    if config.redirect_url and not _is_web_url(config.redirect_url):
        raise BadInputError("redirect_url must start with https:// or http:// and name a host")


def _is_web_url(url: str) -> bool:
    # URL schemes are case-insensitive (RFC 3986 3.1): HTTPS://host is as good as https://host
    parts = urlsplit(url)
    return parts.scheme.lower() in ("http", "https") and bool(parts.netloc)


def _check_conditions(config: StudyConfig) -> None:
    if not isinstance(config.conditions, list):
        raise BadInputError("conditions must be a list")
    names = []
    for condition in config.conditions:
        if not isinstance(condition, dict) or not isinstance(condition.get("name"), str):
            raise BadInputError('each condition must be an object with a "name"')
        unknown = set(condition) - {"name", *CONDITION_OVERRIDES}
        if unknown:
            allowed = ", ".join(CONDITION_OVERRIDES)
            raise BadInputError(f"condition keys {sorted(unknown)} unknown (allowed: {allowed})")
        if not condition["name"].strip() or len(condition["name"]) > 100:
            raise BadInputError("a condition name must be 1-100 characters")
        names.append(condition["name"])
    if len(set(names)) != len(names):
        raise BadInputError("condition names must be unique")


def _check_prior_from(config: StudyConfig) -> None:
    source = config.prior_from
    if source is None:
        return
    if isinstance(source, list):
        if not source or not all(isinstance(x, str) for x in source):
            raise BadInputError("prior_from as a list must hold participant ids")
        return
    if not isinstance(source, dict) or not isinstance(source.get("study"), str):
        raise BadInputError('prior_from must be {"study": slug, "min_queries": n} or a list')
    if set(source) - {"study", "min_queries"}:
        raise BadInputError('prior_from takes only "study" and "min_queries"')
    if not _is_int(source.get("min_queries", 1)) or source.get("min_queries", 1) < 1:
        raise BadInputError("prior_from.min_queries must be an integer >= 1")


def check_config(config: StudyConfig) -> None:
    """Raise BadInputError with a clear message unless ``config`` is usable."""
    if config.acquisition not in ACQUISITIONS:
        raise BadInputError(f"acquisition must be one of {', '.join(ACQUISITIONS)}")
    _check_numbers(config)
    _check_transition_prior(config)
    _check_texts(config)
    _check_conditions(config)
    _check_prior_from(config)


def config_of(study: Study) -> StudyConfig:
    """The typed configuration of ``study``."""
    return StudyConfig.from_json(study.config)


def participant_config(participant: Participant) -> StudyConfig:
    """The configuration a participant runs: the study's, with their condition's overrides."""
    return config_of(participant.study).for_condition(participant.condition)


def get(*, session: Session, slug: str) -> Study | None:
    """Return the study with ``slug``, or None."""
    return session.scalars(select(Study).where(Study.slug == slug)).one_or_none()


PARTICIPANT_STATUSES = ("open", "paused", "closed")


def get_public_or_raise(*, session: Session, slug: str) -> Study:
    """Return the study with ``slug`` if participants may know of it (open, paused or closed:
    not a draft), or raise NotFoundError."""
    study = get(session=session, slug=slug)
    if study is None or study.status not in PARTICIPANT_STATUSES:
        raise NotFoundError(f"no study {slug!r}")
    return study


def get_or_raise(*, session: Session, slug: str, open_only: bool = True) -> Study:
    """Return the (open) study with ``slug`` or raise NotFoundError."""
    study = get(session=session, slug=slug)
    if study is None or (open_only and not study.is_open):
        raise NotFoundError(f"no open study {slug!r}")
    return study


def list_open(*, session: Session) -> list[Study]:
    """Return every open study, oldest first."""
    return list(session.scalars(select(Study).where(Study.is_open).order_by(Study.id)))


def create(*, session: Session, slug: str, name: str, config: StudyConfig) -> Study:
    """Create a study (slug must be new)."""
    if get(session=session, slug=slug) is not None:
        raise BadInputError(f"study {slug!r} exists")
    study = Study(
        slug=slug, name=name, config=asdict(config.validate()), config_version=CONFIG_VERSION
    )
    session.add(study)
    session.flush()
    return study
