"""Issue 27, item 9: the study form and the admin API report every invalid field at once, each
named by its form label (not its internal key), the form with a summary at its top."""

from __future__ import annotations

import re

import pytest

from app.study.config import StudyConfig
from app.study.errors import InvalidFieldsError
from app.study.models import Study
from app.web.admin import forms
from tests.web.helpers import ADMIN, SLUG
from tests.web.test_preview_pilot import csrf_of, logged_in


def _create(env, query_db_path, slug: str = "two", **config: object):  # noqa: ANN001, ANN202
    body = {"slug": slug, "name": "Two", "config": {"query_db": str(query_db_path), **config}}
    return env.client().post("/api/v1/admin/studies", json=body, headers=ADMIN)


def _by_field(response) -> dict[str, dict]:  # noqa: ANN001
    assert response.status_code == 422, response.text
    return {e["field"]: e for e in response.json()["errors"]}


def test_the_api_lists_two_bad_settings_with_their_labels(env, query_db_path) -> None:  # noqa: ANN001
    before = env.counts()
    errors = _by_field(_create(env, query_db_path, n_queries=0, consent_text=""))
    assert set(errors) == {"n_queries", "consent_text"}
    assert errors["n_queries"]["label"] == "Hierarchical queries N"
    assert errors["consent_text"]["label"] == "Consent text"
    assert all(e["message"] for e in errors.values())
    assert env.counts() == before


def test_the_service_checks_report_every_problem_not_the_first(env, query_db_path) -> None:  # noqa: ANN001
    """Problems only the study service finds (beyond the API schema's types and bounds)."""
    before = env.counts()
    bad = {
        "transition_prior": [[0.5, 0.6], [0.5, 0.5]],
        "redirect_url": "javascript:alert(1)",
        "practice_query": 100_000,
    }
    errors = _by_field(_create(env, query_db_path, **bad))
    assert set(errors) == set(bad)
    assert errors["redirect_url"]["label"] == "Redirect URL"
    assert errors["practice_query"]["message"] == "must be a query of the database (0..299)"
    patched = env.client().patch(
        f"/api/v1/admin/studies/{SLUG}", json={"config": bad}, headers=ADMIN
    )
    assert set(_by_field(patched)) == set(bad)
    assert env.counts() == before


def test_a_taken_slug_alone_is_409_and_with_other_errors_is_listed(env, query_db_path) -> None:  # noqa: ANN001
    taken = _create(env, query_db_path, slug=SLUG)
    assert taken.status_code == 409 and taken.json()["errors"][0]["field"] == "slug"
    both = _by_field(_create(env, query_db_path, slug=SLUG, redirect_url="ftp://x"))
    assert set(both) == {"slug", "redirect_url"}


def test_cross_checks_run_only_on_settings_that_passed_their_own() -> None:
    config = StudyConfig(n_queries="x", attention_checks=1, samples=202, rating_modes=9)
    with pytest.raises(InvalidFieldsError) as caught:
        config.validate()
    fields = [e.field for e in caught.value.errors]
    # n_queries is not a number: the attention check's "needs N >= 2" is not claimed as well
    assert fields == ["n_queries", "samples", "rating_modes"]
    assert caught.value.errors[0].problem == "must be a whole number"
    assert "Hierarchical queries N (n_queries)" in caught.value.detail


def _form(env, query_db_path, **changes: str) -> tuple:  # noqa: ANN001
    admin = logged_in(env)
    form = {k: v for k, v in forms.form_values(None).items() if v != ""}
    form.update(slug="f1", name="Form study", query_db=str(query_db_path), samples="200")
    form.update(changes, csrf_token=csrf_of(admin, "/admin/studies/new"))
    return admin, admin.post("/admin/studies", data=form, follow_redirects=False)


def _summary(html: str) -> str:
    match = re.search(r'<div class="error-summary".*?</div>', html, re.S)
    assert match, "no error summary"
    return match.group(0)


def test_the_form_shows_every_error_in_a_summary_at_the_top_by_label(env, query_db_path) -> None:  # noqa: ANN001
    before = env.counts()
    _admin, page = _form(env, query_db_path, n_queries="0", consent_text="  ", samples="202")
    assert page.status_code == 422
    summary = _summary(page.text)
    assert page.text.index("error-summary") < page.text.index("<fieldset")  # above the fields
    links = re.findall(r'<li><a href="#([^"]+)">([^<]+)</a>: ([^<]+)</li>', summary)
    assert links == [
        ("f-n_queries", "Hierarchical queries N", "must be between 1 and 1000"),
        ("f-samples", "Posterior samples M", "must be a multiple of 4 between 4 and 100000"),
        ("f-consent_text", "Consent text", "must not be empty"),
    ]
    assert "3 problems" in summary
    for name in ("n_queries", "samples", "consent_text"):  # each error beside its field
        beside = rf'<div class="field[^"]*has-error[^"]*">\s*<label for="f-{name}">'
        assert re.search(beside, page.text), name
        assert f'id="{name}-error"' in page.text
    shown = re.sub(r"<[^>]+>", " ", summary)
    assert not re.search(r"n_queries|consent_text", shown)  # no internal names shown
    assert env.counts() == before


def test_a_condition_error_and_a_setting_error_show_together(env, query_db_path) -> None:  # noqa: ANN001
    _admin, page = _form(
        env,
        query_db_path,
        redirect_url="ftp://x",
        condition_name_0="a",
        condition_samples_0="10",
        prior_from_study="test",
        prior_from_min_queries="x",
    )
    assert page.status_code == 422
    links = re.findall(r'<li><a href="#([^"]+)">([^<]+)</a>', _summary(page.text))
    assert links == [
        ("f-prior_from_study", "Prior from study"),
        ("f-conditions", "Between-subject conditions"),
        ("f-redirect_url", "Redirect URL"),
    ]
    assert "condition &#39;a&#39;, Posterior samples M: must be a multiple of 4" in page.text
    assert 'id="f-conditions"' in page.text


def test_a_valid_form_still_creates_the_study(env, query_db_path) -> None:  # noqa: ANN001
    _admin, page = _form(env, query_db_path)
    assert page.status_code == 303, page.text
    assert env.count(Study) == 2
