"""Texts may change after the start (versioned); settings that affect learning stay locked;
every configuration is listed by GET /api/v1/admin/studies/{slug}/config-versions."""

from __future__ import annotations

import re

from app.study.research.admin import EDITABLE_AFTER_START
from tests.web.helpers import ADMIN, SLUG, Participant
from tests.web.test_preview_pilot import csrf_of, logged_in, stored

VERSIONS = f"/api/v1/admin/studies/{SLUG}/config-versions"


def patch(env, config: dict):  # noqa: ANN001, ANN201
    return env.client().patch(
        f"/api/v1/admin/studies/{SLUG}", json={"config": config}, headers=ADMIN
    )


def started(env) -> Participant:  # noqa: ANN001
    p = Participant(env.client())
    p.ok("consent", {"agree": True})
    return p


def test_a_text_typo_is_fixed_after_the_start_and_participants_see_it(env) -> None:  # noqa: ANN001
    p = started(env)
    fixed = patch(env, {"instructions_text": "Watch both clips, then choose."})
    assert fixed.status_code == 200, fixed.text
    assert fixed.json()["config_version"] == 2
    assert p.state()["step"]["text"] == "Watch both clips, then choose."
    for key, value in (("public_title", "Cars"), ("full_text", "Full."), ("max_minutes", 30)):
        assert patch(env, {key: value}).status_code == 200, key
    assert set(EDITABLE_AFTER_START) >= {"consent_text", "target_size", "quota", "max_minutes"}
    assert not {"n_queries", "samples", "acquisition", "conditions"} & set(EDITABLE_AFTER_START)
    versions = env.client().get(VERSIONS, headers=ADMIN).json()
    assert [(v["version"], v["changed"]) for v in versions] == [
        (1, []),
        (2, ["instructions_text"]),
        (3, ["public_title"]),
        (4, ["full_text"]),
        (5, ["max_minutes"]),
    ]
    assert (
        versions[-1]["config"]["max_minutes"] == 30 and versions[0]["config"]["max_minutes"] == 120
    )
    assert versions[0]["created_at"]


def test_settings_that_affect_learning_stay_locked_and_name_their_fields(env) -> None:  # noqa: ANN001
    started(env)
    before = stored(env)
    refused = patch(env, {"n_queries": 5, "samples": 400, "consent_title": "Typo fixed"})
    assert refused.status_code == 409
    detail = refused.json()["detail"]
    assert "n_queries, samples are locked" in detail and "consent_title" not in detail
    assert stored(env) == before  # nothing changed, the text neither
    config = env.client().get(f"/api/v1/admin/studies/{SLUG}", headers=ADMIN).json()
    assert config["config_version"] == 1 and config["config"]["consent_title"] != "Typo fixed"
    same = patch(env, {"n_queries": config["config"]["n_queries"]})  # unchanged: not a change
    assert same.status_code == 200


def test_condition_quotas_change_after_the_start_but_not_their_overrides(make_env) -> None:  # noqa: ANN001
    env = make_env(conditions=[{"name": "a"}, {"name": "b", "acquisition": "random"}])
    started(env)
    quotas = [{"name": "a", "quota": 2}, {"name": "b", "acquisition": "random", "quota": 3}]
    assert patch(env, {"conditions": quotas}).status_code == 200
    changed = [{"name": "a"}, {"name": "b", "acquisition": "information"}]
    refused = patch(env, {"conditions": changed})
    assert refused.status_code == 409 and "conditions is locked" in refused.json()["detail"]
    renamed = [{"name": "a", "quota": 2}, {"name": "c", "acquisition": "random", "quota": 3}]
    assert patch(env, {"conditions": renamed}).status_code == 409


def test_versions_need_the_admin_and_a_known_study(env) -> None:  # noqa: ANN001
    assert env.client().get(VERSIONS).status_code == 401
    missing = env.client().get("/api/v1/admin/studies/nope/config-versions", headers=ADMIN)
    assert missing.status_code == 404 and "nope" in missing.json()["detail"]


def test_the_dashboard_form_keeps_texts_and_recruitment_editable_after_the_start(env) -> None:  # noqa: ANN001
    started(env)
    admin = logged_in(env)
    page = admin.get(f"/admin/studies/{SLUG}/edit")
    assert page.status_code == 200 and "settings that affect learning are locked" in page.text

    def disabled(name: str) -> bool:
        tag = re.search(rf'<(input|textarea|select)[^>]*name="{name}"[^>]*>', page.text).group(0)
        return " disabled" in tag

    assert disabled("n_queries") and disabled("acquisition") and disabled("condition_name_0")
    assert not disabled("consent_text") and not disabled("public_title")
    assert not disabled("target_size") and not disabled("max_minutes")
    assert not disabled("condition_quota_0") and disabled("condition_samples_0")
    token = csrf_of(admin, f"/admin/studies/{SLUG}/edit")
    form = {  # what the browser sends: the enabled fields only
        "csrf_token": token,
        "name": "Renamed",
        "consent_text": "Agree? It takes about {minutes} minutes.",
        "public_title": "Cars",
        "target_size": "40",
    }
    saved = admin.post(f"/admin/studies/{SLUG}/edit", data=form, follow_redirects=False)
    assert saved.status_code == 303, saved.text
    versions = env.client().get(VERSIONS, headers=ADMIN).json()
    assert versions[-1]["changed"] == ["consent_text", "public_title", "target_size"]
    assert versions[-1]["config"]["n_queries"] == versions[0]["config"]["n_queries"]
    bad = admin.post(
        f"/admin/studies/{SLUG}/edit", data={**form, "target_size": "-1"}, follow_redirects=False
    )
    assert bad.status_code == 422 and "target_size" in bad.text
    assert len(env.client().get(VERSIONS, headers=ADMIN).json()) == len(versions)
