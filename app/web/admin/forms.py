"""The dashboard's HTML forms: study form values ⇄ configuration dicts, and the calls of the
admin services behind each form (create, edit, open/pause/close, delete, dry run).

The study form's fields are the settings declared in ``app.study.studies`` (``SETTINGS``: kind,
label, help, bounds, fieldset); the service checks every field at once and its error lists
each problem with its field (``InvalidFieldsError.errors``), shown beside the field and in a
summary at the top of the form."""

from __future__ import annotations

from dataclasses import asdict

from fastapi import Request
from sqlalchemy.orm import Session

from app.study import studies
from app.study.config import (
    CONDITION_OVERRIDES,
    SETTINGS,
    TRANSITION_KINDS,
    StudyConfig,
    config_of,
    label_of,
)
from app.study.errors import BadInputError, FieldError, InvalidFieldsError, StudyError
from app.study.models import Study
from app.study.research import admin, dashboard
from app.web import auth
from app.web.dryrun import DRY_RUN_SIZE
from app.web.dryrun.jobs import jobs_of
from app.web.storable import check_form
from app.worlds.registry import database_world, get_world

TRANSITION_KINDS = (*TRANSITION_KINDS, "matrix")
CONDITION_ROWS = 4
DRY_RUN_USERS = ("oracle", "noisy")
# The form's fieldsets and the settings in each, in declaration order (SETTINGS).
GROUPS = (
    ("model", "Model"),
    ("flow", "Flow and learning"),
    ("texts", "Texts and completion"),
    ("recruitment", "Recruitment"),
    ("quality", "Data quality"),
)


def _fields(*kinds: str) -> tuple[str, ...]:
    return tuple(n for n, s in SETTINGS.items() if s.kind in kinds and s.group)


INT_FIELDS, TEXT_FIELDS = _fields("int"), _fields("text", "choice")
OPTIONAL_FIELDS = _fields("optional_text")
OVERRIDES = tuple(SETTINGS[n] for n in CONDITION_OVERRIDES)


async def read_form(request: Request) -> dict[str, str]:
    """The submitted form as a dict of strings, after checking its CSRF token and that the
    database can store every field (``check_form``: else the 422 page naming the field)."""
    form = await request.form()
    values = {k: v for k, v in form.items() if isinstance(v, str)}
    auth.verify_csrf(request, values.get(auth.CSRF_FIELD))
    check_form(values)
    return values


def form_values(study: Study | None) -> dict[str, str]:
    """The form's initial values: the study's configuration, or the defaults for a new one."""
    config = config_of(study) if study is not None else StudyConfig()
    data = asdict(config)
    values = {k: "" if data[k] is None else str(data[k]) for k in (*INT_FIELDS, *TEXT_FIELDS)}
    values.update({k: data[k] or "" for k in OPTIONAL_FIELDS})
    G = config.transition_prior
    values["transition_prior"] = G if isinstance(G, str) else "matrix"
    values["transition_matrix"] = "" if isinstance(G, str) else matrix_text(G)
    for i, condition in enumerate(config.conditions[:CONDITION_ROWS]):
        for key in ("name", *CONDITION_OVERRIDES):
            values[f"condition_{key}_{i}"] = str(condition.get(key, ""))
    source = config.prior_from
    if isinstance(source, dict):
        values["prior_from_study"] = source.get("study", "")
        values["prior_from_min_queries"] = str(source.get("min_queries", ""))
    values["slug"] = study.slug if study is not None else ""
    values["name"] = study.name if study is not None else ""
    return values


def matrix_text(G: list[list[float]]) -> str:
    """A matrix as text, one row per line."""
    return "\n".join(" ".join(f"{x:g}" for x in row) for row in G)


def _int(values: dict[str, str], key: str) -> int | str:
    """The number typed in field ``key``, or the text as typed (the checks name it)."""
    raw = values.get(key, "").strip()
    try:
        return int(raw)
    except ValueError:
        return raw


def _number(text: str) -> float | str:
    try:
        return float(text)
    except ValueError:
        return text


def _matrix(raw: str) -> list[list[float | str]]:
    """The rows of matrix G as typed (a non-number stays text: the checks name it)."""
    rows = [[_number(x) for x in line.replace(",", " ").split()] for line in raw.splitlines()]
    return [row for row in rows if row]


def _conditions(values: dict[str, str]) -> list[dict]:
    out = []
    for i in range(CONDITION_ROWS):
        name = values.get(f"condition_name_{i}", "").strip()
        if not name:
            continue
        condition: dict = {"name": name}
        for s in OVERRIDES:
            key = f"condition_{s.name}_{i}"
            if not values.get(key, "").strip():
                continue  # the study's value
            condition[s.name] = values[key] if s.kind != "int" else _int(values, key)
        out.append(condition)
    return out


def config_from_form(values: dict[str, str]) -> dict:
    """The configuration dict of a submitted form, values as typed where they do not parse
    (the study service checks every field at once and names each one that is wrong)."""
    config: dict = {k: _int(values, k) for k in INT_FIELDS}
    config.update({k: values.get(k, "") for k in TEXT_FIELDS})
    config.update({k: values.get(k, "").strip() or None for k in OPTIONAL_FIELDS})
    kind = values.get("transition_prior", "uniform")
    if kind == "matrix":
        config["transition_prior"] = _matrix(values.get("transition_matrix", ""))
    else:
        config["transition_prior"] = kind
    config["conditions"] = _conditions(values)
    source = values.get("prior_from_study", "").strip()
    config["prior_from"] = None
    if source:
        config["prior_from"] = {"study": source}
        if values.get("prior_from_min_queries", "").strip():
            config["prior_from"]["min_queries"] = _int(values, "prior_from_min_queries")
    return config


# Where each input is on the form, in the order of the form (the error summary's links).
FORM_ORDER = (
    "slug",
    "name",
    *(n for group in ("model", "flow") for n, s in SETTINGS.items() if s.group == group),
    "prior_from",
    "conditions",
    *(n for group, _ in GROUPS[2:] for n, s in SETTINGS.items() if s.group == group),
)
ANCHORS = {"prior_from": "f-prior_from_study", "conditions": "f-conditions"}


def error_summary(errors: dict[str, str]) -> list[dict[str, str]]:
    """The form's errors in the order of the form: each field's label, problem and anchor."""
    rank = {name: i for i, name in enumerate(FORM_ORDER)}
    ordered = sorted(errors, key=lambda name: rank.get(name, len(rank)))
    return [
        {
            "field": name,
            "label": label_of(name),
            "problem": errors[name],
            "anchor": ANCHORS.get(name, f"f-{name}"),
        }
        for name in ordered
    ]


def form_context(
    study: Study | None,
    values: dict[str, str] | None,
    errors: dict[str, str] | None = None,
    message: str | None = None,
    *,
    locked: bool = False,
) -> dict:
    """Everything the study form template needs."""
    return {
        "study": None if study is None else {"slug": study.slug, "name": study.name},
        "db_world": database_world_of(study),
        "values": values if values is not None else form_values(study),
        "errors": errors or {},
        "error_summary": error_summary(errors or {}),
        "message": message,
        "locked": locked,
        # once a participant started, only these stay editable (admin.EDITABLE_AFTER_START)
        "after_start": admin.EDITABLE_AFTER_START,
        "groups": [
            (title, [s for s in SETTINGS.values() if s.group == group]) for group, title in GROUPS
        ],
        "overrides": OVERRIDES,
        "transition_kinds": TRANSITION_KINDS,
        "condition_rows": range(CONDITION_ROWS),
    }


def database_world_of(study: Study | None) -> dict | None:
    """``{"name", "title"}`` of the world of the saved study's query database (a new study:
    the default database's), or None if that file cannot be read (issue 30)."""
    path = config_of(study).query_db if study is not None else StudyConfig().query_db
    try:
        world = get_world(database_world(path))
    except (OSError, ValueError, ImportError):
        return None
    return {"name": world.name, "title": world.title}


def _failed(study: Study | None, values: dict, exc: StudyError, *, locked: bool = False) -> dict:
    """The form again with every error the service found, each beside its field."""
    if isinstance(exc, InvalidFieldsError):
        found = list(exc.errors)
    elif exc.field:  # one error about one input (e.g. a locked setting)
        found = [FieldError(exc.field, label_of(exc.field), exc.detail)]
    else:
        return form_context(study, values, {}, exc.detail, locked=locked)
    errors: dict[str, str] = {}
    for e in found:
        errors[e.field] = f"{errors[e.field]}; {e.problem}" if e.field in errors else e.problem
    return form_context(study, values, errors, None, locked=locked)


def create_study(*, session: Session, form: dict[str, str], resources) -> str | dict:  # noqa: ANN001
    """Create a draft study from the form: its slug, or the form context with the errors."""
    config = config_from_form(form)
    try:
        study = admin.create_study(
            session=session,
            slug=form.get("slug", "").strip(),
            name=form.get("name", "").strip() or form.get("slug", ""),
            config=config,
            resources=resources,
        )
    except StudyError as exc:
        session.rollback()
        return _failed(None, form, exc)
    return study.slug


def update_study(*, session: Session, slug: str, form: dict[str, str], resources) -> str | dict:  # noqa: ANN001
    """Save an edited study: its slug, or the form context with the errors."""
    study = studies.get_or_raise(session=session, slug=slug, open_only=False)
    locked = admin.has_started(session=session, study=study)
    if locked:  # the locked fields are disabled (not sent): they keep the study's values
        form = {**form_values(study), **form}
    config = config_from_form(form)
    if locked:  # send only what may change (a form round trip may reformat e.g. a matrix G)
        kept = (*admin.EDITABLE_AFTER_START, "conditions")
        config = {k: v for k, v in config.items() if k in kept}
    form = {**form, "slug": slug}
    try:
        admin.update_study(
            session=session, slug=slug, resources=resources, name=form.get("name"), config=config
        )
    except StudyError as exc:
        session.rollback()
        return _failed(study, form, exc, locked=locked)
    return slug


def edit_context(*, session: Session, slug: str) -> dict:
    """The filled study form, marked locked once a real participant has started."""
    study = studies.get_or_raise(session=session, slug=slug, open_only=False)
    locked = admin.has_started(session=session, study=study)
    message = (
        "A participant has started this study, so the settings that affect learning are "
        "locked. Its name, texts, public title and recruitment settings (target size, quotas, "
        "time limit) may still change (each change is stored as a new configuration "
        "version). Clone the study for a changed design."
        if locked
        else None
    )
    return form_context(study, None, message=message, locked=locked)


def studies_overview(*, session: Session) -> dict:
    """Every study with its status and participant counts (real and simulated)."""
    rows = []
    for summary in admin.list_studies(session=session):
        study, config = summary.study, config_of(summary.study)
        rows.append(
            {
                "slug": study.slug,
                "name": study.name,
                "status": study.status,
                "config_version": study.config_version,
                "n_queries": config.n_queries,
                "conditions": dashboard.conditions_of(config),
                "counts": summary.counts,
            }
        )
    return {"studies": rows}


def start_dry_run(*, session: Session, slug: str, n: int, user: str, request: Request) -> dict:
    """Start a dry run of ``n`` simulated participants; the job id and where to poll it."""
    admin.get_for_dry_run(session=session, slug=slug)
    low, high = DRY_RUN_SIZE
    if not low <= n <= high:
        raise BadInputError(f"a dry run takes {low} to {high} simulated participants")
    if user not in DRY_RUN_USERS:
        raise BadInputError(f"the simulated user must be one of {', '.join(DRY_RUN_USERS)}")
    app = request.app
    job = jobs_of(app).start(session=session, app=app, slug=slug, n=n, user=user, queries=None)
    return {"id": job.id, "status_url": f"/api/v1/admin/dry-runs/{job.id}"}
