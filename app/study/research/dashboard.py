"""What the researcher dashboard shows: a study's participants by state, one participant's
answers, posterior after each query and ratings. Read-only services returning plain data."""

from __future__ import annotations

import statistics
from datetime import UTC, datetime

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.core.model import ModelSpec
from app.core.naming import NamedPosterior
from app.study import seeds
from app.study.cohort import Cohort, cohort_filter, is_completed, kind_of
from app.study.config import StudyConfig, config_of, participant_config
from app.study.errors import NotFoundError
from app.study.learning import snapshots as snapshot_rows
from app.study.learning.runtime import LearningRuntime
from app.study.models import (
    CheckAnswer,
    Exclusion,
    Participant,
    PosteriorSnapshot,
    RatingItem,
    ShownSubquery,
    Study,
)
from app.study.research import admin, analysis, evidence, exports, monitoring
from app.study.session import flow, recruitment

EXPORTS = ("participants", "subqueries", "ratings", "posteriors")  # long format
MORE_EXPORTS = ("summary", "events", "checks")  # per participant; per event; per check shown
GROUPS = ("real", "pilot", "simulated")  # the dashboard's panels (preview: never shown)


def conditions_of(config: StudyConfig) -> list[str]:
    """The names of the study's between-subject conditions (none: an empty list)."""
    return [c["name"] for c in config.conditions]


def _median(values: list[float]) -> float | None:
    return statistics.median(values) if values else None


def _participant_row(p: Participant, now: datetime, exclusion: Exclusion | None = None) -> dict:
    return {
        "id": p.id,
        "external_id": p.external_id,
        "condition": p.condition,
        "phase": p.phase,
        "state": admin.participant_state(p),
        "simulated": p.simulated,
        "kind": kind_of(p),
        "pilot": kind_of(p) == "pilot",
        "excluded": exclusion is not None,
        "exclusion": None
        if exclusion is None
        else {"rule": exclusion.rule, "reason": exclusion.reason, "by": exclusion.created_by},
        "created_at": p.created_at.isoformat(),
        "last_seen_at": p.last_seen_at.isoformat(),
        "last_seen_minutes": round((now - p.last_seen_at).total_seconds() / 60, 1),
        "finished_at": p.finished_at and p.finished_at.isoformat(),
        "learning_queries": p.learning_queries,  # set when the learning phase ended
        "learning_stop": p.learning_stop,  # the stopping rule's reason, None: ran to N
    }


def _group_summary(
    session: Session, people: list[Participant], now: datetime, exclusions: dict
) -> dict:
    """Counts by state, median times and the rows of one group (the median times are over
    the participants not excluded). ``completed`` is ``cohort.is_completed``'s (finished, not
    excluded); ``completed_excluded`` the finished participants who are excluded."""
    rows = [_participant_row(p, now, exclusions.get(p.id)) for p in people]
    counts = {state: sum(1 for r in rows if r["state"] == state) for state in admin.STATES}
    counts["completed"] = sum(1 for p in people if is_completed(p, excluded=p.id in exclusions))
    finished_excluded = [p for p in people if p.phase == "done" and p.id in exclusions]
    counts["completed_excluded"] = len(finished_excluded)
    counted = [p for p in people if p.id not in exclusions]
    totals = [
        (p.finished_at - p.created_at).total_seconds()
        for p in counted
        if p.phase == "done" and p.finished_at is not None
    ]
    return {
        "counts": counts,
        "total": len(rows),
        "excluded": sum(1 for r in rows if r["excluded"]),
        "median_seconds_per_query": _median(
            analysis.query_durations(session, [p.id for p in counted])
        ),
        "median_seconds_total": _median(totals),
        "participants": rows,
    }


def condition_balance(config: StudyConfig, rows: list[dict]) -> list[dict]:
    """Per condition: completed, active (started or in progress) and all participants of
    ``rows`` (the dashboard passes the real participants who are not excluded)."""
    names = conditions_of(config) + sorted(
        {r["condition"] or "" for r in rows} - set(conditions_of(config))
    )
    out = []
    for name in names:
        mine = [r for r in rows if (r["condition"] or "") == name]
        active = sum(1 for r in mine if r["state"] in ("started", "in_progress"))
        completed = sum(1 for r in mine if r["state"] == "completed" and not r["excluded"])
        out.append(
            {
                "condition": name or "(none)",
                "completed": completed,
                "active": active,
                "all": len(mine),
            }
        )
    return out


def study_dashboard(
    *,
    session: Session,
    study: Study,
    now: datetime | None = None,
    cohort: Cohort | None = None,
) -> dict:
    """Return the live dashboard of a study: real, pilot and simulated participants apart
    (preview never), the excluded ones marked, the condition balance of the real ones not
    excluded, the export links (with the ``cohort``'s query) and the monitoring."""
    now = now or datetime.now(UTC)
    _mark_timed_out(session, study, now)
    config = config_of(study)
    everyone = Cohort(kinds=GROUPS, include_excluded=True)
    people = list(
        session.scalars(
            select(Participant)
            .where(Participant.study_id == study.id, cohort_filter(everyone))
            .order_by(Participant.created_at, Participant.id)
        )
    )
    exclusions = {
        e.participant_id: e
        for e in session.scalars(select(Exclusion).where(Exclusion.study_id == study.id))
    }
    groups = {
        kind: _group_summary(session, [p for p in people if kind_of(p) == kind], now, exclusions)
        for kind in GROUPS
    }
    counted = [r for r in groups["real"]["participants"] if not r["excluded"]]
    return {
        "study": _study_summary(study, config),
        "generated_at": now.isoformat(),
        **groups,
        "conditions": condition_balance(config, counted),
        "target": {  # the recruitment panel's target line, redrawn by the page
            **recruitment.admission(session=session, study=study, now=now).as_dict(),
            "completed_excluded": groups["real"]["counts"]["completed_excluded"],
        },
        "exports": export_links(study.slug, cohort),
        "more_exports": more_export_links(study.slug, cohort),
        "monitoring": monitoring.study_monitoring(session=session, study=study, now=now),
    }


def export_links(slug: str, cohort: Cohort | None = None, kinds=EXPORTS) -> list[dict]:  # noqa: ANN001
    """The CSV and JSON links of the export ``kinds`` of a study, each with the query of
    ``cohort`` when it is not the default."""
    query = cohort_query(cohort)
    base = f"/api/v1/admin/studies/{slug}/export"
    return [
        {"name": f"{name}.{fmt}", "url": f"{base}/{name}.{fmt}{query}"}
        for name in kinds
        for fmt in ("csv", "json")
    ]


def more_export_links(slug: str, cohort: Cohort | None = None) -> list[dict]:
    """The summary and events exports and the Psych-DS ZIP of a study."""
    query = cohort_query(cohort)
    base = f"/api/v1/admin/studies/{slug}/export"
    links = [
        {"name": f"{name}.{fmt}", "url": f"{base}/{name}.{fmt}{query}"}
        for name in MORE_EXPORTS
        for fmt in ("csv", "json")
    ]
    return [*links, {"name": "psychds.zip", "url": f"{base}/psychds.zip{query}"}]


def cohort_query(cohort: Cohort | None) -> str:
    """The query string that selects ``cohort`` (empty for the default: real, excluded out)."""
    if cohort is None:
        return ""
    kinds = set(cohort.kinds)
    parts = []
    for kind in ("simulated", "pilot"):
        if kind in kinds:
            parts.append(f"{kind}={'all' if 'real' in kinds else 'true'}")
    if cohort.include_excluded:
        parts.append("excluded=true")
    return ("?" + "&".join(parts)) if parts else ""


def _mark_timed_out(session: Session, study: Study, now: datetime) -> None:
    """Let the recruitment rules mark sessions over the time limit (helper module; optional)."""
    try:
        from app.study.session import recruitment
    except ImportError:  # pragma: no cover - before the recruitment module exists
        return
    mark = getattr(recruitment, "mark_timed_out", None)
    if mark is not None:
        mark(session=session, study=study, now=now)
        session.flush()


def _study_summary(study: Study, config: StudyConfig) -> dict:
    return {
        "slug": study.slug,
        "name": study.name,
        "status": study_status(study),
        "config_version": study.config_version,
        "n_queries": config.n_queries,
        "n_ratings": config.n_ratings,
        "modes": config.modes,
        "subqueries": config.subqueries,
        "acquisition": config.acquisition,
        "conditions": conditions_of(config),
    }


def study_status(study: Study) -> str:
    """draft / open / paused / closed."""
    return study.status


def shown_clip(
    *,
    session: Session,
    participant: Participant,
    resources: LearningRuntime,
    db_query: int,
    node: int,
) -> dict:
    """The clip of node ``node`` of a query the participant was shown (404 otherwise)."""
    shown = session.scalars(
        select(ShownSubquery.id).where(
            ShownSubquery.participant_id == participant.id,
            ShownSubquery.db_query == db_query,
            (ShownSubquery.context_node == node)
            | (ShownSubquery.node_a == node)
            | (ShownSubquery.node_b == node),
        )
    ).first()
    if shown is None:
        raise NotFoundError("the participant was not shown this clip")
    return resources.clip(participant_config(participant), db_query, node)


def _answers(session: Session, participant_id: str) -> list[dict]:
    rows = session.scalars(
        select(ShownSubquery)
        .where(ShownSubquery.participant_id == participant_id)
        .order_by(ShownSubquery.query_index, ShownSubquery.subquery)
    )
    return [
        {
            "query_index": r.query_index,
            "subquery": r.subquery,
            "db_query": r.db_query,
            "context_node": r.context_node,
            "nodes": {"A": r.node_a, "B": r.node_b},
            "left": r.left,
            "choice": r.choice,  # the tree option (A = node 2p+1): the model's
            "choice_on_screen": r.choice and flow.screen_label(r.choice, r.left),
            "side_chosen": None
            if r.choice in (None, seeds.SAME)  # unanswered, or "about the same": no side
            else ("left" if r.choice == r.left else "right"),
            "rt_ms": r.rt_ms,
            "replays": r.replays,
            "answered_at": r.answered_at and r.answered_at.isoformat(),
        }
        for r in rows
    ]


def _ratings(session: Session, participant_id: str) -> list[dict]:
    items = session.scalars(
        select(RatingItem)
        .where(RatingItem.participant_id == participant_id)
        .order_by(RatingItem.item_index)
    )
    return [
        {
            "item_index": item.item_index,
            "db_query": item.db_query,
            "variant": rating.variant,
            "kind": analysis.VARIANT_KIND.get(rating.variant, rating.variant),
            "rating": rating.value,
            "w": item.variants.get(rating.clip_id, {}).get("w"),
            "rt_ms": item.rt_ms,
        }
        for item in items
        for rating in item.ratings
    ]


def _diagnostics(snapshots: list[PosteriorSnapshot]) -> list[dict]:
    return [
        {
            "iteration": s.iteration,
            "rhat": s.diagnostics.get("rhat"),
            "ess": s.diagnostics.get("ess"),
            "acceptance": s.diagnostics.get("acceptance"),
            "seconds": s.seconds,
            "n_samples": s.n_samples,
        }
        for s in snapshots
    ]


def posterior_marginals(
    spec_names: list[str], features: list[str], named: NamedPosterior, modes: int
) -> dict:
    """Per parameter group (w1 … wk, alpha1 … alpha(k-1)) and feature: mean, box, histogram,
    of the samples in the reported naming (``snapshots.named``)."""
    samples, weights = named.samples, named.weights
    d = len(features)
    groups = [f"w{j + 1}" for j in range(modes)] + [f"alpha{j + 1}" for j in range(modes - 1)]
    out = {}
    for g, group in enumerate(groups):
        cells = []
        for i in range(d):
            values = samples[:, g * d + i]
            cells.append(
                {
                    "name": spec_names[g * d + i],
                    "feature": features[i],
                    **analysis.box_summary(values, weights),
                    "histogram": analysis.weighted_histogram(values, weights, bins=24),
                }
            )
        out[group] = cells
    return out


def participant_detail(
    *,
    session: Session,
    participant: Participant,
    resources: LearningRuntime,
    iteration: int | None = None,
) -> dict:
    """Return one participant's answers, posterior at ``iteration`` (default: the latest),
    per-iteration diagnostics and posterior means, and ratings. Every per-mode figure is of
    the modes in the one naming the product reports (``snapshots.named``), with its
    ``naming_certainty`` per iteration: how sure it is which mode is which. ``evidence``: the
    model evidence once learning ended (``research.evidence.view``; computed and stored on
    this first view for a participant stored before it existed), else None."""
    study = participant.study
    config = participant_config(participant)
    spec = config.model_spec()
    features = list(resources.query_db(config).feature_names)
    found = evidence.participant_evidence(  # commits: computed now for earlier participants
        session=session, participant=participant, resources=resources
    )
    snapshots = list(
        session.scalars(
            select(PosteriorSnapshot)
            .where(PosteriorSnapshot.participant_id == participant.id)
            .order_by(PosteriorSnapshot.iteration)
        )
    )
    iterations = [s.iteration for s in snapshots]
    if iteration is None and iterations:
        iteration = iterations[-1]
    if iteration is not None and iteration not in iterations:
        raise NotFoundError(f"no posterior after {iteration} queries for this participant")
    named = {s.iteration: snapshot_rows.named(s, spec) for s in snapshots}
    chosen = named.get(iteration) if iteration is not None else None
    means = [{"iteration": i, **_means(spec, n)} for i, n in named.items()]
    return {
        "participant": _participant_row(
            participant, datetime.now(UTC), _exclusion_of(session, participant)
        ),
        "study": {
            "slug": study.slug,
            "name": study.name,
            "n_queries": config.n_queries,
            "modes": config.modes,
        },
        "features": features,
        "answers": _answers(session, participant.id),
        "iterations": iterations,
        "iteration": iteration,
        "marginals": chosen
        and posterior_marginals(spec.parameter_names(), features, chosen, config.modes),
        "posterior_means": means,
        "naming_certainty": [{"iteration": i, "certainty": n.certainty} for i, n in named.items()],
        "evidence": evidence.view(found),
        "diagnostics": _diagnostics(snapshots),
        "ratings": _ratings(session, participant.id),
        "checks": _checks(session, participant.id),
    }


def _checks(session: Session, participant_id: str) -> list[dict]:
    """The participant's attention checks and comprehension questions as shown and answered
    (the rows of the checks export)."""
    stmt = select(CheckAnswer).where(CheckAnswer.participant_id == participant_id)
    rows = session.scalars(stmt.order_by(CheckAnswer.kind, CheckAnswer.check_index))
    return [
        {**exports.check_row(c), "shown_at": _iso(c.shown_at), "answered_at": _iso(c.answered_at)}
        for c in rows
    ]


def _iso(t: datetime | None) -> str | None:
    return None if t is None else t.isoformat()


def _exclusion_of(session: Session, participant: Participant) -> Exclusion | None:
    return session.scalars(
        select(Exclusion).where(Exclusion.participant_id == participant.id)
    ).first()


def _means(spec: ModelSpec, named: NamedPosterior) -> dict:
    mean = named.mean()
    d = spec.features
    groups = [f"w{j + 1}" for j in range(spec.modes)]
    groups += [f"alpha{j + 1}" for j in range(spec.modes - 1)]
    return {g: np.round(mean[i * d : (i + 1) * d], 4).tolist() for i, g in enumerate(groups)}
