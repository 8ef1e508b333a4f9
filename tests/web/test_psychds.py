"""The Psych-DS ZIP (issue 12, item 7) checked against the rules the project follows
(docs/dashboard.md, "Psych-DS"): the required files, the data file names, JSON-LD keys, every
CSV column in ``variableMeasured`` with a description, UTF-8 with a header row, the
configuration of every config version, a codebook, timestamps with their zone; and the data
files agree with the JSON exports row for row, for the default cohort and for ``pilot=all``."""

from __future__ import annotations

import csv
import io
import json
import re
import zipfile

import pytest
from sqlalchemy import select

from app.study.db import make_sessionmaker
from app.study.models import Participant as ParticipantRow
from app.study.models import Study, StudyConfigVersion
from app.study.research import psychds
from tests.web.helpers import ADMIN, SLUG, answering

DATA_RE = re.compile(r"^data/study-[a-zA-Z0-9]+_[a-zA-Z0-9]+_data\.csv$")
JSON_LD_KEYS = {"@context", "@type", "name", "schemaVersion", "description", "variableMeasured"}


@pytest.fixture
def study(env):  # noqa: ANN001, ANN201
    """A finished real participant, a pilot one half-way, and a second config version row."""
    done = answering(env, "P-done", "ABAB", rating=3)
    pilot = answering(env, "P-pilot", "A")
    with make_sessionmaker(env.engine)() as session:
        session.get(ParticipantRow, pilot.id).pilot = True
        row = session.scalars(select(Study).where(Study.slug == SLUG)).one()
        existing = session.scalars(
            select(StudyConfigVersion.version).where(StudyConfigVersion.study_id == row.id)
        ).all()
        if not existing:  # a study saved before versions were stored: its first version
            session.add(StudyConfigVersion(study_id=row.id, version=1, config=row.config))
        session.add(
            StudyConfigVersion(
                study_id=row.id,
                version=max(existing, default=1) + 1,
                config={**row.config, "consent_title": "Consent, typo fixed"},
                changed=["consent_title"],
            )
        )
        session.commit()
    return {"done": done, "pilot": pilot}


def download(env, **params: str) -> zipfile.ZipFile:  # noqa: ANN001
    url = f"/api/v1/admin/studies/{SLUG}/export/psychds.zip"
    response = env.client().get(url, params=params, headers=ADMIN)
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "application/zip"
    assert "attachment" in response.headers["content-disposition"]
    return zipfile.ZipFile(io.BytesIO(response.content))


def check_structure(package: zipfile.ZipFile) -> dict[str, list[dict]]:
    """Validate the package against the project's Psych-DS rules; the data files' rows."""
    names = package.namelist()
    assert "dataset_description.json" in names and "codebook.md" in names
    data = [n for n in names if n.startswith("data/")]
    assert data, "a Psych-DS dataset needs a data/ folder with data files"
    assert all(DATA_RE.match(n) for n in data), data
    texts = {n: package.read(n).decode("utf-8") for n in names}  # every file is UTF-8
    description = json.loads(texts["dataset_description.json"])
    assert set(description) >= JSON_LD_KEYS
    assert description["@context"] == "https://schema.org/"
    assert description["@type"] == "Dataset"
    assert description["schemaVersion"] == psychds.SCHEMA_VERSION
    assert description["name"] and description["description"]
    measured = {v["name"]: v for v in description["variableMeasured"]}
    assert all(v["@type"] == "PropertyValue" for v in measured.values())
    rows: dict[str, list[dict]] = {}
    for name in data:
        reader = csv.reader(io.StringIO(texts[name]))
        header = next(reader)  # a header row
        assert header and len(set(header)) == len(header)
        missing = [c for c in header if c not in measured]
        assert not missing, (name, missing)
        for column in header:
            assert measured[column]["description"], column
            assert "undocumented" not in measured[column]["description"], column
            assert f"`{column}`" in texts["codebook.md"]
        rows[name] = list(csv.DictReader(io.StringIO(texts[name])))
    assert measured["rt_ms"]["unitText"] == "ms"
    assert measured["t_ms"]["unitText"] == "ms"
    configs = sorted(n for n in names if n.startswith("config/"))
    assert configs == ["config/config-v1.json", "config/config-v2.json"]
    v2 = json.loads(texts["config/config-v2.json"])
    assert v2["changed"] == ["consent_title"]
    assert v2["config"]["consent_title"] == "Consent, typo fixed"
    return rows


def json_export(env, kind: str, **params: str) -> list[dict]:  # noqa: ANN001
    url = f"/api/v1/admin/studies/{SLUG}/export/{kind}.json"
    response = env.client().get(url, params=params, headers=ADMIN)
    assert response.status_code == 200, response.text
    return response.json()


def _same(text: str, value: object) -> bool:
    if value is None:
        return text == ""
    if isinstance(value, bool):
        return text == str(value)
    if isinstance(value, float):
        return float(text) == pytest.approx(value)
    if isinstance(value, (dict, list)):
        return json.loads(text) == value
    return text == str(value)


@pytest.mark.parametrize("params", [{}, {"pilot": "all"}])
def test_the_package_is_valid_psychds_and_agrees_with_the_json_exports(
    env,
    study,
    params,  # noqa: ANN001
) -> None:
    rows = check_structure(download(env, **params))
    assert set(rows) == {psychds.data_file_name(SLUG, k) for k in psychds.KINDS}
    for kind in psychds.KINDS:
        table = rows[psychds.data_file_name(SLUG, kind)]
        reference = json_export(env, kind, **params)
        assert len(table) == len(reference), kind
        for text_row, json_row in zip(table, reference, strict=True):
            for column, value in json_row.items():
                assert _same(text_row[column], value), (kind, column, text_row[column], value)
    people = {r["participant_id"] for r in rows[psychds.data_file_name(SLUG, "participants")]}
    expected = {study["done"].id} | ({study["pilot"].id} if params else set())
    assert people == expected
    events = rows[psychds.data_file_name(SLUG, "events")]
    assert events and {e["event_type"] for e in events} == {"play", "ended"}
    stamps = [r["answered_at"] for r in rows[psychds.data_file_name(SLUG, "subqueries")]]
    assert all(s.endswith("+00:00") for s in stamps if s)


def test_keyword_values_are_made_alphanumeric() -> None:
    assert psychds.keyword("demo-study_2") == "demostudy2"
    assert psychds.keyword("---") == "study"
    name = psychds.data_file_name("my-study_x", "summary")
    assert name == "data/study-mystudyx_summary_data.csv" and DATA_RE.match(name)


def test_every_column_of_any_k_is_described() -> None:
    features = ["road_boundary", "speed", "lane_centre", "proximity", "heading"]
    columns = ["a_clip", "context_speed", "w_heading", "before_alpha2[4]", "rating_mean_w3"]
    for column in columns:
        assert psychds.describe(column, features), column
    assert psychds.describe("nonsense", features) is None


def test_a_study_without_version_rows_exports_its_current_configuration(env) -> None:  # noqa: ANN001
    with make_sessionmaker(env.engine)() as session:
        row = session.scalars(select(Study).where(Study.slug == SLUG)).one()
        for version in session.scalars(
            select(StudyConfigVersion).where(StudyConfigVersion.study_id == row.id)
        ):
            session.delete(version)
        session.commit()
        [only] = psychds.config_versions(session, row)
        current = (row.config_version, row.config)
    assert (only["version"], only["config"]) == current and only["changed"] == []
    package = download(env)
    assert f"config/config-v{current[0]}.json" in package.namelist()
    description = json.loads(package.read("dataset_description.json"))
    assert description["name"] == current[1].get("public_title", "Test study")
    codebook = package.read("codebook.md").decode("utf-8")
    assert "## data/study-test_summary_data.csv" in codebook
    empty = list(
        csv.reader(io.StringIO(package.read(psychds.data_file_name(SLUG, "ratings")).decode()))
    )
    assert len(empty) == 1  # no participant: the header row alone
