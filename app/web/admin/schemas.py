"""Request and response bodies of the admin API. A study's configuration (``StudyConfigIn``)
is derived from the settings' declarations in ``app.study.studies`` (types and bounds); the
study services check the rest (G row-stochastic, s equal to the query database's, ...)."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import Depends, Query
from pydantic import BaseModel, ConfigDict, Field, StrictInt, StringConstraints, create_model

from app.study.cohort import Cohort
from app.study.config import SETTINGS, Setting
from app.web.dryrun import DRY_RUN_SIZE
from app.web.storable import StorableModel

Name = Annotated[str, StringConstraints(min_length=1, max_length=200, strip_whitespace=True)]
Slug = Annotated[str, StringConstraints(pattern=r"^[a-z0-9][a-z0-9_-]{0,63}$")]
PositiveInt = Annotated[StrictInt, Field(ge=1)]


class Strict(StorableModel):
    """Unknown keys are refused (a typo must not be silently ignored), and so are the values
    no database can store (``StorableModel``)."""

    model_config = ConfigDict(extra="forbid")


def _setting_type(s: Setting, *, bounded: bool = True) -> object:
    """The pydantic type of a study setting, from its declaration (``SETTINGS``)."""
    if s.kind == "int":
        if not bounded:  # a condition's override: the service checks it, naming the condition
            return StrictInt
        return Annotated[StrictInt, Field(ge=s.low, le=s.high, multiple_of=s.multiple_of)]
    if s.kind == "text":
        return Annotated[str, StringConstraints(min_length=1, max_length=s.high)]
    if s.kind == "optional_text":
        return Annotated[str, StringConstraints(max_length=s.high)]
    if s.kind == "choice":
        return Literal[s.choices]
    if s.kind == "transition_prior":
        return Literal[s.choices] | list[list[float]]
    if s.kind == "conditions":
        return list[ConditionIn]
    if s.kind == "prior_from":
        return PriorFromIn | Annotated[list[str], Field(min_length=1)]
    raise ValueError(f"setting {s.name} of kind {s.kind} has no API type")


class PriorFromIn(Strict):
    """Take the prior from the final posteriors of an earlier study's participants."""

    study: Slug
    min_queries: PositiveInt = 50


class ConditionBase(Strict):
    """A between-subject condition and what it overrides."""

    name: Annotated[str, StringConstraints(min_length=1, max_length=100)]


# The keys a condition may override are the settings declared with override=True; their
# bounds are the study's checks (so the message names the condition).
ConditionIn = create_model(
    "ConditionIn",
    __base__=ConditionBase,
    __doc__=ConditionBase.__doc__,
    **{
        name: (_setting_type(s, bounded=False) | None, None)
        for name, s in SETTINGS.items()
        if s.override
    },
)


class StudyConfigBase(Strict):
    """A study's configuration; every key is optional (the defaults of ``StudyConfig``)."""

    def changes(self) -> dict:
        """The keys the request set (null clears completion_code, redirect_url, prior_from)."""
        return self.model_dump(exclude_unset=True, exclude_none=False)


# One field per editable setting, typed and bounded by its declaration in app/study/config.py.
StudyConfigIn = create_model(
    "StudyConfigIn",
    __base__=StudyConfigBase,
    __doc__=StudyConfigBase.__doc__,
    **{
        name: (_setting_type(s) | None, Field(None, description=s.help))
        for name, s in SETTINGS.items()
        if s.editable
    },
)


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

    n: Annotated[StrictInt, Field(ge=DRY_RUN_SIZE[0], le=DRY_RUN_SIZE[1])] = 5
    user: Literal["oracle", "noisy"] = "oracle"
    queries: PositiveInt | None = None


def cohort_query(
    simulated: str = Query("false", description="false (left out), true (only them) or all"),
    pilot: str = Query("false", description="false (left out), true (only them) or all"),
    excluded: str = Query("false", description="false (respected) or true (included)"),
) -> Cohort:
    """The cohort of a request's query parameters (``Cohort.parse``; a bad value: 422)."""
    return Cohort.parse(simulated=simulated, pilot=pilot, excluded=excluded)


CohortDep = Annotated[Cohort, Depends(cohort_query)]


def monitoring_cohort_query(
    simulated: str = Query("false", description="false (left out), true (only them) or all"),
    pilot: str = Query("false", description="false (left out), true (only them) or all"),
    excluded: str = Query("true", description="true (included, the default) or false"),
) -> Cohort:
    """The monitoring page's cohort: as ``cohort_query`` but the excluded ones included by
    default (screened-out and timed-out participants always have an exclusion)."""
    return Cohort.parse(simulated=simulated, pilot=pilot, excluded=excluded)


MonitoringCohortDep = Annotated[Cohort, Depends(monitoring_cohort_query)]
