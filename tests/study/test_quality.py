"""Data-quality rules (app.study.session.checks): check placement, check content, flag rules."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from app.driving.querydb import build_query_database
from app.driving.sampling import MANOEUVRES
from app.study.config import StudyConfig
from app.study.models import Participant
from app.study.session import checks


@dataclass
class Answer:
    """What ``compute_flags`` reads of a ShownSubquery row."""

    choice: str | None
    left: str
    rt_ms: int | None = 1000
    events: list | None = None


def trial(total_ms: float, *, watched: float = 5000, hidden: tuple = (), speed: float = 1) -> list:
    events = [{"type": "shown", "t_ms": 0, "speed": speed}]
    for start, end in hidden:
        events += [{"type": "hidden", "t_ms": start}, {"type": "visible", "t_ms": end}]
    events.append({"type": "choose", "t_ms": total_ms})
    return events + [{"type": "watched", "clip": o, "ms": watched} for o in ("context", "A", "B")]


def names(flags: list[dict]) -> list[str]:
    return [f["flag"] for f in flags]


@given(st.integers(1, 1000), st.integers(0, 10))
def test_placements_are_inside_sorted_and_spread(n: int, c: int) -> None:
    places = checks.attention_placements(n, c)
    if n < 2 or c == 0:
        assert places == []
        return
    assert len(places) == c and places == sorted(places)
    assert all(1 <= p <= n - 1 for p in places)  # never before the first or after the last
    assert places == [min(n - 1, max(1, (i + 1) * n // (c + 1))) for i in range(c)]
    if c < n:  # room for all: distinct and evenly spread (gaps differ by at most one query)
        gaps = np.diff([0, *places, n])
        assert len(set(places)) == c and gaps.max() - gaps.min() <= 1


@pytest.fixture(scope="module")
def db():  # noqa: ANN201
    return build_query_database(300, 2, 0)


def test_check_pairs_drift_against_a_lane_keeping_option(db) -> None:  # noqa: ANN001
    pairs = checks.check_pairs(db)
    assert pairs and pairs == checks.check_pairs(db)
    for pair in pairs:
        odd = 2 * pair.context + (1 if pair.expected == "A" else 2)
        other = 2 * pair.context + (2 if pair.expected == "A" else 1)
        assert MANOEUVRES[db.manoeuvre[pair.db_query, odd]] == "drift_shoulder"
        assert MANOEUVRES[db.manoeuvre[pair.db_query, other]] in checks.LANE_KEEPING
        clip = db.clip(pair.db_query, odd)
        edge = max(abs(x) for x, *_ in clip["ego"])
        assert edge > max(abs(x) for x, *_ in db.clip(pair.db_query, other)["ego"])


def test_check_content_is_a_function_of_the_seed(db) -> None:  # noqa: ANN001
    a = checks.attention_content(db, 41, 0)
    assert a == checks.attention_content(db, 41, 0)
    assert a["question"] == checks.ROAD_QUESTION and a["left"] in "AB"
    assert a["nodes"] == {"A": 2 * a["context"] + 1, "B": 2 * a["context"] + 2}
    seen = {(checks.attention_content(db, s, 0)["db_query"]) for s in range(30)}
    assert len(seen) >= 3  # different participants see different checks
    firsts = [checks.attention_content(db, 5, i)["db_query"] for i in range(3)]
    assert len(set(firsts)) == 3  # one participant's checks differ while pairs last


def test_a_database_without_drifts_cannot_have_checks() -> None:
    flat = build_query_database(30, 2, 0, drift_fraction=0.0)
    assert checks.check_pairs(flat) == ()
    checks.check_query_db(StudyConfig(attention_checks=0), flat)
    with pytest.raises(checks.BadInputError) as caught:
        checks.check_query_db(StudyConfig(attention_checks=1), flat)
    assert caught.value.field == "attention_checks"


def test_same_side_needs_six_answers_and_the_share() -> None:
    config = StudyConfig()
    left = [Answer("A", "A") for _ in range(5)]
    assert checks.compute_flags(answers=left, trial_events=[], config=config) == []
    six = [*left, Answer("B", "B")]
    (flag,) = checks.compute_flags(answers=six, trial_events=[], config=config)
    assert flag["flag"] == "same_side" and "100% of 6 answers on the left" in flag["detail"]
    mixed = [*six, *(Answer("B", "A") for _ in range(1))]  # 6 of 7 left: 86 % < 95 %
    assert checks.compute_flags(answers=mixed, trial_events=[], config=config) == []
    low = StudyConfig(flag_same_side_share=80)
    assert names(checks.compute_flags(answers=mixed, trial_events=[], config=low)) == ["same_side"]
    right = [Answer("B", "A") for _ in range(8)]  # option B drawn right, chosen every time
    (flag,) = checks.compute_flags(answers=right, trial_events=[], config=config)
    assert "on the right" in flag["detail"]
    unanswered = [Answer(None, "A") for _ in range(10)]
    assert checks.compute_flags(answers=unanswered, trial_events=[], config=config) == []


@given(st.lists(st.tuples(st.sampled_from("AB"), st.sampled_from("AB")), max_size=40))
def test_same_side_flag_matches_its_definition(pairs: list[tuple[str, str]]) -> None:
    answers = [Answer(choice, left) for choice, left in pairs]
    flagged = "same_side" in names(
        checks.compute_flags(answers=answers, trial_events=[], config=StudyConfig())
    )
    on_left = sum(choice == left for choice, left in pairs)
    share = max(on_left, len(pairs) - on_left) / len(pairs) if pairs else 0
    assert flagged == (len(pairs) >= 6 and share >= 0.95)


def test_too_fast_from_the_median_time_to_answer() -> None:
    config = StudyConfig()
    fast = [Answer("A", "AB"[i % 2], events=trial(4000)) for i in range(4)]
    (flag,) = checks.compute_flags(answers=fast, trial_events=[], config=config)
    assert flag["flag"] == "too_fast" and "median time to answer 4000 ms" in flag["detail"]
    slow = [Answer("A", "AB"[i % 2], events=trial(12_000)) for i in range(4)]
    assert checks.compute_flags(answers=slow, trial_events=[], config=config) == []
    # at 4x clip speed 3 s is 12 s of clip time: not too fast
    sped = [Answer("A", "AB"[i % 2], events=trial(3000, watched=1250, speed=4)) for i in range(4)]
    assert checks.compute_flags(answers=sped, trial_events=[], config=config) == []
    two = fast[:2]  # fewer than 3 timed answers: no median rule
    assert checks.compute_flags(answers=two, trial_events=[], config=config) == []
    untimed = [Answer("A", "AB"[i % 2], rt_ms=10) for i in range(6)]  # no events: unknown
    assert checks.compute_flags(answers=untimed, trial_events=[], config=config) == []


def test_too_fast_measures_against_the_study_s_own_clip_length() -> None:
    """A world of 3-s clips (navigation): 7 s to answer is watching both options, not too fast
    (against driving's 5-s clips it would be); 4 s still is."""
    config = StudyConfig()
    seven = [Answer("A", "AB"[i % 2], events=trial(7000)) for i in range(4)]
    assert names(checks.compute_flags(answers=seven, trial_events=[], config=config)) == [
        "too_fast"
    ]
    assert checks.compute_flags(answers=seven, trial_events=[], config=config, clip_ms=3000) == []
    four = [Answer("A", "AB"[i % 2], events=trial(4000)) for i in range(4)]
    (flag,) = checks.compute_flags(answers=four, trial_events=[], config=config, clip_ms=3000)
    assert "below the clips' 6000 ms" in flag["detail"]


def test_too_fast_when_an_option_was_not_watched_to_its_end() -> None:
    answers = [Answer("A", "A", events=trial(12_000, watched=2000)), Answer("B", "A")]
    (flag,) = checks.compute_flags(answers=answers, trial_events=[], config=StudyConfig())
    assert flag == {"flag": "too_fast", "detail": "1 answers before both clips were watched"}


def test_hidden_tab_sums_hidden_time_over_trials() -> None:
    config = StudyConfig(flag_hidden_seconds=30)
    events = [trial(1, hidden=((1000, 21_000),)), trial(1, hidden=((0, 5000), (6000, 11_000)))]
    assert checks.hidden_ms(events[1]) == 10_000
    # 30 s hidden in total is not *more than* 30 s
    assert checks.compute_flags(answers=[], trial_events=events, config=config) == []
    config = StudyConfig(flag_hidden_seconds=29)
    (flag,) = checks.compute_flags(answers=[], trial_events=events, config=config)
    assert flag == {"flag": "hidden_tab", "detail": "page hidden 30 s during trials"}


def test_hidden_time_tolerates_any_event_list() -> None:
    assert checks.hidden_ms(None) == 0 and checks.hidden_ms("x") == 0
    assert checks.hidden_ms([1, "a", {"type": "hidden"}, {"type": "hidden", "t_ms": "5"}]) == 0
    open_end = [{"type": "hidden", "t_ms": 100}, {"type": "blur", "t_ms": 400}]
    assert checks.hidden_ms(open_end) == 300
    assert checks.watched_ms([{"type": "watched", "clip": "A", "ms": True}]) == {}


@given(st.lists(st.tuples(st.sampled_from(["hidden", "visible", "blur"]), st.integers(0, 10**6))))
def test_hidden_time_is_never_negative_nor_above_the_trial(raw: list[tuple[str, int]]) -> None:
    events = [{"type": kind, "t_ms": t} for kind, t in sorted(raw, key=lambda e: e[1])]
    total = checks.hidden_ms(events)
    assert 0 <= total <= (events[-1]["t_ms"] - events[0]["t_ms"] if events else 0)


def test_set_flags_keeps_other_flags_and_first_times() -> None:
    p = Participant(flags=[{"flag": "attention_check", "detail": "x", "at": "t0"}])
    fresh = checks.set_flags(p, [{"flag": "same_side", "detail": "d"}], rules=checks.FLAG_RULES)
    assert fresh == ["same_side"]
    first = next(f for f in p.flags if f["flag"] == "same_side")["at"]
    fresh = checks.set_flags(p, [{"flag": "same_side", "detail": "d2"}], rules=checks.FLAG_RULES)
    assert fresh == []
    assert [f["flag"] for f in p.flags] == ["attention_check", "same_side"]
    assert p.flags[1] == {"flag": "same_side", "detail": "d2", "at": first}
    assert checks.set_flags(p, [], rules=checks.FLAG_RULES) == []
    assert [f["flag"] for f in p.flags] == ["attention_check"]  # a pattern gone clears it


def test_quality_settings_are_checked_naming_the_field() -> None:
    for bad, field in (
        ({"screen_out_url": "ftp://example.org/{code}"}, "screen_out_url"),
        ({"screen_out_url": "https://"}, "screen_out_url"),
        ({"attention_checks": 11}, "attention_checks"),
        ({"attention_checks": 1, "n_queries": 1}, "attention_checks"),
        ({"attention_fail": "reject"}, "attention_fail"),
        ({"comprehension_check": "yes"}, "comprehension_check"),
        ({"comprehension_attempts": 0}, "comprehension_attempts"),
        ({"flag_same_side_share": 49}, "flag_same_side_share"),
        ({"flag_hidden_seconds": 0}, "flag_hidden_seconds"),
        ({"flags_exclude": "maybe"}, "flags_exclude"),
        ({"screen_out_code": "x" * 101}, "screen_out_code"),
        ({"screened_out_text": "  "}, "screened_out_text"),
    ):
        with pytest.raises(checks.BadInputError) as caught:
            StudyConfig(**bad).validate()
        assert caught.value.field == field, bad
    ok = StudyConfig(screen_out_url="HTTPS://app.prolific.com/submissions/complete?cc={code}")
    assert ok.validate() is ok


def test_every_check_drift_is_plain_to_see_and_the_rest_are_left_out(db) -> None:  # noqa: ANN001
    """A check pair is a labelled drift against a lane-keeping option whose re-planned deep
    drift (the clip the check shows) has over half of the car on the shoulder for a second,
    inside the road edge, and whose other car stays inside the lanes; the rest are left out."""
    from app.driving import checkdrift
    from app.driving.dynamics import ASPHALT_HALF_WIDTH, ROAD_HALF_WIDTH, lateral_extent

    pairs = set(checks.check_pairs(db))
    drift = MANOEUVRES.index("drift_shoulder")
    keeping = [MANOEUVRES.index(m) for m in checks.LANE_KEEPING]
    labelled = 0
    for q in range(len(db)):
        for context in range((db.n_nodes - 1) // 2):
            for expected, odd, other in (("A", 1, 2), ("B", 2, 1)):
                a, b = 2 * context + odd, 2 * context + other
                if db.manoeuvre[q, a] != drift or db.manoeuvre[q, b] not in keeping:
                    continue
                labelled += 1
                clip = checks.check_drift_clip(db, q, context, expected)
                ego = np.array(clip["ego"])
                half = lateral_extent(ego[:, 2])
                share = np.clip(np.abs(ego[:, 0]) + half - ASPHALT_HALF_WIDTH, 0, 2 * half)
                ego_b, _ = db.segment_states(q, b)
                keeps = (np.abs(ego_b[:, 0]) + lateral_extent(ego_b[:, 2])).max()
                fair = (
                    (share / (2 * half) >= 0.5).sum() >= 10
                    and (np.abs(ego[:, 0]) + half).max() <= ROAD_HALF_WIDTH + 1e-6
                    and not clip["collision"]["any"]
                    and ASPHALT_HALF_WIDTH - keeps >= checks.MIN_INSIDE
                )
                assert (checks.CheckPair(q, context, expected) in pairs) == fair
    assert pairs and labelled > len(pairs) - 1
    assert checkdrift.MIN_SHARE >= 0.5 and checkdrift.MIN_STEPS >= 10
