"""Who counts, everywhere (issue 12): the exports, the analysis, the dashboard's groups and
condition balance all follow ``app.study.cohort``: real participants with exclusions respected
by default; ``simulated``, ``pilot`` (false|true|all) and ``excluded`` (false|true) ask for
more; preview participants never appear; a bad value is 422 and names the parameter."""

from __future__ import annotations

import pytest
from sqlalchemy import select

from app.study.db import make_sessionmaker
from app.study.models import Exclusion, Study
from app.study.models import Participant as ParticipantRow
from tests.web.helpers import ADMIN, SLUG, Participant, dry_run, logged_in


def _set(env, pid: str, **values: object) -> None:  # noqa: ANN001
    with make_sessionmaker(env.engine)() as session:
        row = session.get(ParticipantRow, pid)
        for key, value in values.items():
            setattr(row, key, value)
        session.commit()


def _exclude(env, pid: str, rule: str = "manual", reason: str = "talked on the phone") -> None:  # noqa: ANN001
    with make_sessionmaker(env.engine)() as session:
        study = session.scalars(select(Study).where(Study.slug == SLUG)).one()
        session.add(Exclusion(study_id=study.id, participant_id=pid, rule=rule, reason=reason))
        session.commit()


@pytest.fixture
def people(make_env):  # noqa: ANN001, ANN201
    """One participant of every kind (consented), and a real one who is excluded."""
    env = make_env(conditions=[{"name": "info"}, {"name": "rand", "acquisition": "random"}])
    made = {}
    for name in ("real", "excluded", "pilot", "preview"):
        person = Participant(env.client(), f"P-{name}")
        person.ok("consent", {"agree": True})
        made[name] = person.id
    client = env.client()
    sim = client.post(
        f"/api/v1/studies/{SLUG}/participants", json={"simulated": True}, headers=ADMIN
    )
    made["simulated"] = sim.json()["participant_id"]
    _set(env, made["pilot"], pilot=True)
    _set(env, made["preview"], preview=True)
    _exclude(env, made["excluded"])
    return env, made


def ids_of(env, name: str, **params: str) -> set[str]:  # noqa: ANN001
    response = env.client().get(
        f"/api/v1/admin/studies/{SLUG}/export/{name}", params=params, headers=ADMIN
    )
    assert response.status_code == 200, response.text
    return {row["participant_id"] for row in response.json()}


def test_exports_follow_the_cohort_and_never_show_previews(people) -> None:  # noqa: ANN001
    env, p = people
    cases = {
        (): {"real"},
        (("pilot", "all"),): {"real", "pilot"},
        (("pilot", "true"),): {"pilot"},
        (("simulated", "true"),): {"simulated"},
        (("simulated", "all"),): {"real", "simulated"},
        (("excluded", "true"),): {"real", "excluded"},
        (("simulated", "all"), ("pilot", "all"), ("excluded", "true")): {
            "real",
            "excluded",
            "pilot",
            "simulated",
        },
    }
    for params, expected in cases.items():
        for name in ("participants.json", "summary.json"):
            assert ids_of(env, name, **dict(params)) == {p[k] for k in expected}, (params, name)
    rows = (
        env.client()
        .get(
            f"/api/v1/admin/studies/{SLUG}/export/participants.json",
            params={"pilot": "all", "excluded": "true"},
            headers=ADMIN,
        )
        .json()
    )
    by_id = {r["participant_id"]: r for r in rows}
    assert by_id[p["pilot"]]["kind"] == "pilot" and by_id[p["real"]]["kind"] == "real"
    assert by_id[p["excluded"]]["excluded"] is True and by_id[p["real"]]["excluded"] is False


@pytest.mark.parametrize(
    ("params", "field"),
    [
        ({"pilot": "maybe"}, "pilot"),
        ({"excluded": "all"}, "excluded"),
        ({"simulated": "yes"}, "simulated"),
    ],
)
def test_a_bad_cohort_value_is_422_naming_the_parameter(people, params, field) -> None:  # noqa: ANN001
    env, _ = people
    urls = [
        f"/api/v1/admin/studies/{SLUG}/export/participants.csv",
        f"/api/v1/admin/studies/{SLUG}/export/summary.json",
        f"/api/v1/admin/studies/{SLUG}/export/psychds.zip",
        f"/admin/studies/{SLUG}/analysis.json",
        f"/admin/studies/{SLUG}.json",
    ]
    admin = logged_in(env)
    for url in urls:
        response = admin.get(url, params=params, headers=ADMIN)
        assert response.status_code == 422, (url, response.text)
        assert response.json()["detail"].startswith(f"{field} must be"), url


def test_the_dashboard_groups_kinds_and_marks_exclusions(people) -> None:  # noqa: ANN001
    env, p = people
    admin = logged_in(env)
    board = admin.get(f"/admin/studies/{SLUG}.json").json()
    ids = {g: {r["id"] for r in board[g]["participants"]} for g in ("real", "pilot", "simulated")}
    assert ids == {
        "real": {p["real"], p["excluded"]},
        "pilot": {p["pilot"]},
        "simulated": {p["simulated"]},
    }
    seen = {r["id"] for g in ("real", "pilot", "simulated") for r in board[g]["participants"]}
    assert p["preview"] not in seen
    assert p["preview"] not in str(board["monitoring"])
    rows = {r["id"]: r for r in board["real"]["participants"]}
    assert rows[p["excluded"]]["exclusion"] == {
        "rule": "manual",
        "reason": "talked on the phone",
        "by": "admin",
    }
    assert board["real"]["excluded"] == 1 and rows[p["real"]]["exclusion"] is None
    assert board["pilot"]["participants"][0]["pilot"] is True
    balance = {c["condition"]: c["all"] for c in board["conditions"]}
    assert sum(balance.values()) == 1  # the real one not excluded; not pilot, sim, preview
    page = admin.get(f"/admin/studies/{SLUG}")
    assert page.status_code == 200
    assert 'data-group="pilot"' in page.text and "tag-pilot" in page.text
    assert 'title="manual: talked on the phone"' in page.text
    assert "P-preview" not in page.text


def test_the_analysis_counts_the_cohort(people) -> None:  # noqa: ANN001
    env, _ = people
    admin = logged_in(env)

    def analysis(**params: str) -> dict:
        url = f"/admin/studies/{SLUG}/analysis.json"
        response = admin.get(url, params=params)
        assert response.status_code == 200, response.text
        return response.json()

    assert analysis()["n_participants"] == 1
    assert analysis(pilot="all")["n_participants"] == 2
    assert analysis(excluded="true", pilot="all", simulated="all")["n_participants"] == 4
    assert analysis(simulated="true")["cohort"] == {
        "kinds": ["simulated"],
        "include_excluded": False,
    }
    by_condition = analysis(excluded="true")["by_condition"]
    assert [c["condition"] for c in by_condition] == ["info", "rand"]
    assert sum(c["n_participants"] for c in by_condition) == 2
    page = admin.get(f"/admin/studies/{SLUG}/analysis?pilot=all")
    assert page.status_code == 200 and 'id="by-condition"' in page.text
    assert "analysis.json?pilot=all" in page.text


def test_the_dry_run_and_the_analysis_split_by_condition(make_env) -> None:  # noqa: ANN001
    env = make_env(conditions=[{"name": "info"}, {"name": "rand", "acquisition": "random"}])
    report = dry_run(env, n=2, seed=1)
    assert sorted(report.conditions) == ["info", "rand"]  # balanced assignment
    groups = {g["condition"]: g for g in report.as_dict()["by_condition"]}
    assert set(groups) == {"info", "rand"}
    for group in groups.values():
        assert group["participants"] == 1
        assert [row["iteration"] for row in group["mean_r"]] == [0, 1, 2]
        assert group["timing"]["n"] == 4  # 2 queries × 2 sub-queries
    assert "condition info: 1 participants" in report.table()
    admin = logged_in(env)
    data = admin.get(f"/admin/studies/{SLUG}/analysis.json?simulated=true").json()
    by_condition = {c["condition"]: c for c in data["by_condition"]}
    assert set(by_condition) == {"info", "rand"}
    for c in by_condition.values():
        assert c["n_completed"] == c["n_with_posterior"] == c["n_rated"] == 1
        assert c["median_seconds_total"] > 0 and c["median_seconds_per_query"] > 0
        assert len(c["mean_reward_weights"]) == 2  # ŵ1, ŵ2
        assert [r["kind"] for r in c["ratings"]] == data["ratings"]["kinds"]
    page = admin.get(f"/admin/studies/{SLUG}/analysis?simulated=true").text
    section = page[page.index('id="by-condition"') :]
    assert "<svg" in section[: section.index("</section>")]
    assert 'data-condition="rand"' in section
