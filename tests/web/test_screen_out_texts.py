"""The end pages say the one thing to do next on the participant's recruiter's site (issue
27, items 5 and 11f): on Prolific a screen-out code is submitted (never "return" beside a code),
without a code the study is returned; a completion code is submitted; declining returns it."""

from __future__ import annotations

import pytest
from sqlalchemy import update

from app.study.db import make_sessionmaker, transaction
from app.study.models import Participant as ParticipantRow
from tests.web.helpers import Participant

PROLIFIC = {"PROLIFIC_PID": "P1", "STUDY_ID": "st", "SESSION_ID": "se"}
MTURK = {"workerId": "W1", "assignmentId": "A1", "hitId": "H1"}
URL = "https://app.prolific.com/submissions/complete?cc={code}"


def _set_phase(env, participant_id: str, phase: str) -> None:  # noqa: ANN001
    """Put a participant at an end page (a factory: the paths there are tested elsewhere)."""
    with transaction(make_sessionmaker(env.engine)) as session:
        session.execute(
            update(ParticipantRow).where(ParticipantRow.id == participant_id).values(phase=phase)
        )


def _screened_out(env, params: dict) -> dict:  # noqa: ANN001
    p = Participant(env.client(), next(iter(params.values()), None), **params)
    _set_phase(env, p.id, "screened_out")
    return p.state()["step"]


@pytest.mark.parametrize(
    ("params", "config", "says", "never"),
    [
        (
            PROLIFIC,
            {"screen_out_code": "SC1", "screen_out_url": URL},
            "Submit the study on Prolific with this screen-out code",
            "return",
        ),
        (
            PROLIFIC,
            {"screen_out_code": "SC1"},
            "Submit the study on Prolific with this screen-out code",
            "return",
        ),
        (PROLIFIC, {}, "Return the study on Prolific", "submit"),
        (MTURK, {"screen_out_code": "SC1"}, "Paste this code into the HIT", "return"),
        (MTURK, {}, "Return the HIT on Mechanical Turk", "submit"),
        ({}, {"screen_out_code": "SC1"}, "Keep this code", "return"),
        ({}, {}, "You may close this page", "submit"),
    ],
)
def test_the_screen_out_page_gives_one_instruction_per_recruiter(
    make_env,
    params: dict,
    config: dict,
    says: str,
    never: str,  # noqa: ANN001
) -> None:
    env = make_env(**config)
    step = _screened_out(env, params)
    assert step["kind"] == "screened_out" and step["code"] == config.get("screen_out_code")
    assert says in step["instruction"]
    page_text = f"{step['text']} {step['instruction']}".lower()
    assert never not in page_text, page_text  # no contradicting second instruction
    assert ("below" in step["instruction"]) == ("screen_out_url" in config)  # the button


@pytest.mark.parametrize(
    ("params", "redirect", "says"),
    [
        (PROLIFIC, None, "Submit the study on Prolific with this completion code"),
        (PROLIFIC, URL, "Prolific opens in a few seconds with this code filled in"),
        (MTURK, None, "Paste this code into the HIT"),
        ({}, None, "Keep this code"),
    ],
)
def test_the_done_page_says_what_to_do_with_the_code(
    make_env,
    params: dict,
    redirect: str | None,
    says: str,  # noqa: ANN001
) -> None:
    env = make_env(redirect_url=redirect)
    p = Participant(env.client(), next(iter(params.values()), None), **params)
    _set_phase(env, p.id, "done")
    step = p.state()["step"]
    assert step["kind"] == "done" and says in step["instruction"]


@pytest.mark.parametrize(
    ("params", "says"),
    [
        (PROLIFIC, "Please return the study on Prolific"),
        (MTURK, "Please return the HIT on Mechanical Turk"),
        ({}, "You can close this page now."),
    ],
)
def test_declining_says_how_to_give_the_place_back(make_env, params: dict, says: str) -> None:  # noqa: ANN001
    env = make_env()
    p = Participant(env.client(), next(iter(params.values()), None), **params)
    step = p.ok("consent", {"agree": False})["step"]
    assert step["kind"] == "declined" and says in step["instruction"]
    assert "close this page" not in step["text"]  # the default text leaves the next step to it
