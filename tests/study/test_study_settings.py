"""Each study setting is declared once (``StudyConfig``'s fields, ``SETTINGS``); the
checks, the API schema, the form and the doc table are derived from it or held equal here."""

from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

import pytest

from app.core.acquisition import METHODS
from app.study.config import (
    ACQUISITIONS,
    CONDITION_OVERRIDES,
    EDITABLE,
    KINDS,
    SETTINGS,
    StudyConfig,
    doc_table,
)
from app.study.errors import BadInputError
from app.web.admin import forms, schemas

ROOT = Path(__file__).resolve().parents[2]
INTS = [s for s in SETTINGS.values() if s.kind == "int"]


def test_every_field_is_declared_with_help_and_a_known_kind():
    assert list(SETTINGS) == list(StudyConfig.__dataclass_fields__)
    for s in SETTINGS.values():
        assert s.kind in KINDS and s.help, s.name
        assert not s.editable or s.group or s.kind in ("conditions", "prior_from"), s.name
        assert s.default == getattr(StudyConfig(), s.name)


def test_one_list_of_acquisitions_from_the_core():
    assert SETTINGS["acquisition"].choices == METHODS == ACQUISITIONS


@pytest.mark.parametrize("s", INTS, ids=lambda s: s.name)
def test_the_checks_hold_each_integer_to_its_bounds(s):
    config = StudyConfig(n_ratings=0)  # k may change without rating items
    ok = [v for v in (s.low, s.high) if v is not None]
    for value in ok:
        replace(config, **{s.name: value}).validate()
    bad = [s.low - 1] + ([s.high + 1] if s.high is not None else [])
    bad += [s.low + 1] if s.multiple_of else []
    for value in bad:
        with pytest.raises(BadInputError) as caught:
            replace(config, **{s.name: value}).validate()
        assert caught.value.field == s.name and s.name in caught.value.detail


def test_the_api_schema_has_each_editable_setting_with_its_bounds():
    schema = schemas.StudyConfigIn.model_json_schema()
    assert set(schema["properties"]) == set(EDITABLE)
    for s in INTS:
        (typed,) = [t for t in schema["properties"][s.name]["anyOf"] if t["type"] != "null"]
        assert typed.get("minimum") == s.low and typed.get("maximum") == s.high, s.name
        assert typed.get("multipleOf") == s.multiple_of, s.name
    condition = schemas.ConditionIn.model_json_schema()["properties"]
    assert set(condition) == {"name", *CONDITION_OVERRIDES}


def test_the_form_shows_each_setting_of_its_fieldset_and_parses_it_back():
    context = forms.form_context(None, None)
    shown = [s.name for _, group in context["groups"] for s in group]
    groups = [group for group, _ in forms.GROUPS]  # model, flow, texts, recruitment, ...
    on_form = [n for group in groups for n, s in SETTINGS.items() if s.group == group]
    assert shown == on_form
    values = forms.form_values(None)
    config = forms.config_from_form(values)
    defaults = StudyConfig()
    assert {k: config[k] for k in on_form} == {k: getattr(defaults, k) for k in on_form}


def test_the_form_template_renders_every_setting_with_its_bounds():
    import jinja2

    env = jinja2.Environment(loader=jinja2.FileSystemLoader(ROOT / "templates"), autoescape=True)
    context = forms.form_context(None, None)
    html = env.get_template("admin/study_form.html").render(
        **context, csrf_field="csrf_token", csrf_token="t"
    )
    for s in SETTINGS.values():
        if s.group in ("model", "flow", "texts"):
            assert f'id="f-{s.name}"' in html, s.name
    for s in INTS:
        tag = re.search(rf'<input id="f-{s.name}"[^>]*>', html).group(0)
        assert f'min="{s.low}"' in tag and (s.high is None or f'max="{s.high}"' in tag)
        assert f'step="{s.multiple_of or 1}"' in tag


def test_the_docs_table_is_the_declared_one():
    doc = (ROOT / "docs" / "admin-api.md").read_text()
    assert doc_table() in doc, "regenerate the table: doc_table()"


def test_dry_run_sizes_agree_between_the_api_and_the_form():
    from app.web import dryrun

    field = schemas.DryRunIn.model_fields["n"]
    bounds = {type(m).__name__: m for m in field.metadata}
    assert (bounds["Ge"].ge, bounds["Le"].le) == dryrun.DRY_RUN_SIZE == (1, 50)
