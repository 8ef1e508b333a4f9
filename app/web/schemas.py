"""Request bodies of the participant API (responses: the state dicts of app.study.session.state)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, Field, StrictBool, StrictInt, StringConstraints

from app.web.storable import StorableModel

Choice = Literal["A", "B"]
SubqueryChoice = Literal["A", "B", "S"]  # "S": "about the same" (studies with weak_answers on)
# far above any study's N, s or rating items (those are 409 out of turn), far below what the
# database can store (a 64-bit integer overflowed into a 500 before; found by schemathesis)
MAX_INDEX = 1_000_000
Millis = Annotated[float, Field(ge=0, le=86_400_000)]
Param = Annotated[str, StringConstraints(max_length=500)] | StrictInt | float | StrictBool | None
# a trial's focus/blur/visibility changes, plays, replays and watch times (size bounded again
# by flow.MAX_EVENTS_BYTES)
Events = Annotated[list[Any], Field(max_length=2000)] | None
Index = Annotated[StrictInt, Field(ge=0, le=MAX_INDEX)]  # of a query, item, check or attempt
Key = Annotated[str, StringConstraints(max_length=40)]  # a clip, question or option id


class ParticipantIn(StorableModel):
    """Join (or resume) a study from its link."""

    external_id: Annotated[str, StringConstraints(max_length=200)] | None = None
    params: Annotated[
        dict[Annotated[str, StringConstraints(max_length=100)], Param], Field(max_length=50)
    ] = Field(default_factory=dict)
    simulated: StrictBool = False  # a dry-run participant; needs the admin token
    # the pilot link's key (issue 12); the page's ?pilot=KEY in params is read as well
    pilot_key: Annotated[str, StringConstraints(max_length=200)] | None = None


class ParticipantOut(BaseModel):
    """The participant's id and bearer token."""

    participant_id: str
    token: str


class ActionIn(StorableModel):
    """The body of a participant's action: its fields are the keywords of its ``flow`` action."""

    def fields(self) -> dict:
        """The body as keyword arguments of its ``flow`` action (``rt_ms`` in whole ms)."""
        out = {name: getattr(self, name) for name in type(self).model_fields}
        if out.get("rt_ms") is not None:
            out["rt_ms"] = round(out["rt_ms"])
        return out


class ConsentIn(ActionIn):
    """Agree to take part, or decline."""

    agree: StrictBool


class AdvanceIn(ActionIn):
    """Leave the instructions (empty) or the practice sub-query (with its choice)."""

    choice: Choice | None = None
    rt_ms: Millis | None = None
    events: Events = None  # the practice trial's events (focus/blur, plays, watch times)


class AnswerIn(ActionIn):
    """The answer to one sub-query."""

    query_index: Index
    subquery: Annotated[StrictInt, Field(ge=1, le=MAX_INDEX)]
    choice: SubqueryChoice
    rt_ms: Millis
    replays: Annotated[StrictInt, Field(ge=0, le=100_000)] | None = None
    events: Events = None


class RatingIn(ActionIn):
    """The 1-7 ratings of every clip of one rating item."""

    item_index: Index
    ratings: Annotated[
        dict[Key, Annotated[StrictInt, Field(ge=1, le=7)]], Field(min_length=1, max_length=20)
    ]
    rt_ms: Millis
    events: Events = None


class CheckIn(ActionIn):
    """The answer to an attention check: which option ("A" = node 2p+1) leaves the road."""

    check_index: Index
    choice: Choice
    rt_ms: Millis
    events: Events = None


class ComprehensionIn(ActionIn):
    """One attempt at the comprehension questions: question id → chosen option id."""

    attempt: Index
    answers: Annotated[dict[Key, Key], Field(max_length=20)]
    rt_ms: Millis
    events: Events = None
