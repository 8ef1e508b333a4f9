"""Study services: the study configuration and create / get / list."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.study.errors import BadInputError, NotFoundError
from app.study.models import Study

CONFIG_VERSION = 1
ACQUISITIONS = ("information", "volume", "random")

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
    extra: dict = field(default_factory=dict)

    def validate(self) -> StudyConfig:
        """Raise BadInputError unless every value is usable; return self."""
        if self.acquisition not in ACQUISITIONS:
            raise BadInputError(f"acquisition must be one of {ACQUISITIONS}")
        if self.n_queries < 1 or self.n_ratings < 0 or self.subqueries < 1 or self.modes < 1:
            raise BadInputError("n_queries and subqueries must be >= 1, n_ratings >= 0")
        if self.samples < 4 or self.samples % 4:
            raise BadInputError("samples must be a positive multiple of 4 (SMC populations)")
        if self.n_ratings and self.modes != 2:
            raise BadInputError("rating items need k = 2 modes (validation weights of ŵ_1, ŵ_2)")
        return self

    @classmethod
    def from_json(cls, data: dict) -> StudyConfig:
        """Rebuild a config stored by ``asdict``; unknown keys are kept in ``extra``."""
        known = {k: v for k, v in data.items() if k in cls.__dataclass_fields__}
        extra = {k: v for k, v in data.items() if k not in cls.__dataclass_fields__}
        config = cls(**known)
        config.extra.update(extra)
        return config


def config_of(study: Study) -> StudyConfig:
    """The typed configuration of ``study``."""
    return StudyConfig.from_json(study.config)


def get(*, session: Session, slug: str) -> Study | None:
    """Return the study with ``slug``, or None."""
    return session.scalars(select(Study).where(Study.slug == slug)).one_or_none()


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
