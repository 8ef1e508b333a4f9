"""Request and response bodies of the admin API (types and bounds; the study services check
the rest: G row-stochastic, s equal to the query database's, samples a multiple of 4, ...)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictInt, StringConstraints

Acquisition = Literal["information", "volume", "random"]
Text = Annotated[str, StringConstraints(min_length=1, max_length=20_000)]
Name = Annotated[str, StringConstraints(min_length=1, max_length=200, strip_whitespace=True)]
Slug = Annotated[str, StringConstraints(pattern=r"^[a-z0-9][a-z0-9_-]{0,63}$")]
PositiveInt = Annotated[StrictInt, Field(ge=1)]


class Strict(BaseModel):
    """Unknown keys are refused (a typo must not be silently ignored)."""

    model_config = ConfigDict(extra="forbid")


class ConditionIn(Strict):
    """A between-subject condition and what it overrides."""

    name: Annotated[str, StringConstraints(min_length=1, max_length=100)]
    acquisition: Acquisition | None = None
    n_queries: PositiveInt | None = None
    samples: PositiveInt | None = None


class PriorFromIn(Strict):
    """Take the prior from the final posteriors of an earlier study's participants."""

    study: Slug
    min_queries: PositiveInt = 50


class StudyConfigIn(Strict):
    """A study's configuration; every key is optional (the defaults of ``StudyConfig``)."""

    modes: PositiveInt | None = None
    subqueries: PositiveInt | None = None
    transition_prior: Literal["uniform", "identity", "band"] | list[list[float]] | None = None
    n_queries: PositiveInt | None = None
    n_ratings: Annotated[StrictInt, Field(ge=0)] | None = None
    acquisition: Acquisition | None = None
    samples: PositiveInt | None = None
    planner_restarts: PositiveInt | None = None
    screen_particles: Annotated[StrictInt, Field(ge=0, le=100_000)] | None = None
    screen_candidates: Annotated[StrictInt, Field(ge=1, le=100_000)] | None = None
    first_query_pool: Annotated[StrictInt, Field(ge=1, le=1000)] | None = None
    query_db: Text | None = None
    practice_query: Annotated[StrictInt, Field(ge=0)] | None = None
    example_query: Annotated[StrictInt, Field(ge=0)] | None = None
    consent_title: Text | None = None
    consent_text: Text | None = None
    instructions_text: Text | None = None
    declined_text: Text | None = None
    completion_code: Annotated[str, StringConstraints(max_length=100)] | None = None
    redirect_url: Annotated[str, StringConstraints(max_length=2000)] | None = None
    conditions: list[ConditionIn] | None = None
    prior_from: PriorFromIn | Annotated[list[str], Field(min_length=1)] | None = None

    def changes(self) -> dict:
        """The keys the request set (null clears completion_code, redirect_url, prior_from)."""
        return self.model_dump(exclude_unset=True, exclude_none=False)


class StudyIn(Strict):
    """Create a study (as a draft; open it with POST /studies/{slug}/open)."""

    slug: Slug
    name: Name
    config: StudyConfigIn = Field(default_factory=StudyConfigIn)


class StudyPatch(Strict):
    """Rename a study and/or change some configuration keys."""

    name: Name | None = None
    config: StudyConfigIn | None = None


class StudyOut(BaseModel):
    """A study as the admin API returns it."""

    slug: str
    name: str
    status: str
    is_open: bool
    config_version: int
    config: dict
    counts: dict[str, dict[str, int]]


class DryRunIn(Strict):
    """Start a dry run of simulated participants."""

    n: Annotated[StrictInt, Field(ge=1, le=200)] = 5
    user: Literal["oracle", "noisy"] = "oracle"
    queries: PositiveInt | None = None
