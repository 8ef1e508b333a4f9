"""The user-study analysis of the paper's Section VII: pure functions on arrays, and a loader.

- Fig. 5a: ŵ_1 … ŵ_k (final posterior means, the modes in the one naming the product reports,
  with each participant's naming certainty) of every participant, per feature;
- Fig. 5b: the percentage difference of average reward between ŵ_1 and ŵ_2 per participant;
- Fig. 6: ratings per trajectory kind (ŵ_1 … ŵ_k, perturbed, random: the paper's four for
  k = 2) with a within-subject test: Friedman across the kinds present, Wilcoxon signed-rank
  post-hoc pairs, Holm-corrected. For k ≥ 3 also pooled over the modes (ŵ, perturbed,
  random), which every participant rates even when items show a subset of the modes;
- model evidence: per condition, how many participants favour switching (both log Bayes
  factors of the study's model, against one mode and against no switching, above 1 and 2.3).
"""

from __future__ import annotations

import itertools
import math
import statistics
import warnings
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy import stats
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.core.evidence import THRESHOLDS
from app.study.cohort import REAL, Cohort, cohort_filter, completion_counts, is_completed
from app.study.config import config_of, participant_config
from app.study.learning import learning_length, snapshot_row, snapshots
from app.study.learning import posterior as post
from app.study.learning.runtime import LearningRuntime
from app.study.models import Exclusion, Participant, Rating, RatingItem, ShownSubquery, Study
from app.study.research import evidence

MAX_MODES = 6  # StudyConfig.modes' bound


def mode_kinds(modes: int) -> tuple[str, ...]:
    """The rating kinds of a k-mode study: ŵ1 … ŵk, perturbed (every mode's pooled), random."""
    return (*(f"ŵ{j}" for j in range(1, modes + 1)), "perturbed", "random")


KINDS = mode_kinds(2)  # the paper's four
POOLED_KINDS = ("ŵ", "perturbed", "random")  # every mode's ŵ_j pooled as well
# A stored variant ("w3", "w3_perturbed", "random") → its kind, for every k.
VARIANT_KIND = {
    **{f"w{j}": f"ŵ{j}" for j in range(1, MAX_MODES + 1)},
    **{f"w{j}_perturbed": "perturbed" for j in range(1, MAX_MODES + 1)},
    "random": "random",
}
POOLED_KIND = {**VARIANT_KIND, **{f"w{j}": "ŵ" for j in range(1, MAX_MODES + 1)}}


def kinds_present(
    ratings: list[tuple[str, str, float]], modes: int, *, pooled: bool = False
) -> tuple[str, ...]:
    """The kinds of a k-mode study that ``(participant, variant, value)`` rows rate, in
    ``mode_kinds`` order (all of them when there is no rating yet)."""
    kinds = POOLED_KINDS if pooled else mode_kinds(modes)
    by = POOLED_KIND if pooled else VARIANT_KIND
    seen = {by.get(variant, variant) for _, variant, _ in ratings}
    present = tuple(kind for kind in kinds if kind in seen)
    return present or kinds


MIN_TEST_N = 5  # below this the Holm-corrected Wilcoxon pairs cannot reach p < 0.05


def weighted_quantiles(values: np.ndarray, weights: np.ndarray | None, qs: list[float]) -> list:
    """Quantiles ``qs`` (in [0, 1]) of ``values`` (M,) under normalised ``weights`` (M,)."""
    v = np.asarray(values, dtype=float)
    w = np.full(v.shape, 1.0 / len(v)) if weights is None else np.asarray(weights, dtype=float)
    order = np.argsort(v)
    v, w = v[order], w[order]
    cdf = np.cumsum(w) - 0.5 * w
    cdf /= w.sum()
    return [float(np.interp(q, cdf, v)) for q in qs]


def box_summary(values: np.ndarray, weights: np.ndarray | None = None) -> dict[str, float]:
    """5th, 25th, 50th, 75th and 95th (weighted) percentiles and the mean of ``values``."""
    low, q1, median, q3, high = weighted_quantiles(values, weights, [0.05, 0.25, 0.5, 0.75, 0.95])
    w = None if weights is None else np.asarray(weights, dtype=float)
    mean = float(np.average(np.asarray(values, dtype=float), weights=w))
    return {"low": low, "q1": q1, "median": median, "q3": q3, "high": high, "mean": mean}


def weighted_histogram(
    values: np.ndarray, weights: np.ndarray | None, bins: int = 20
) -> dict[str, list[float]]:
    """Density histogram of a weighted marginal: ``{"counts": (bins,), "edges": (bins+1,)}``."""
    counts, edges = np.histogram(values, bins=bins, weights=weights, density=True)
    return {"counts": counts.tolist(), "edges": edges.tolist()}


def percentage_difference(w1: np.ndarray, w2: np.ndarray, mean_features: np.ndarray) -> np.ndarray:
    """100 (ŵ_1·φ̄ − ŵ_2·φ̄) / ((|ŵ_1·φ̄| + |ŵ_2·φ̄|) / 2) per participant (Section VII).

    w1, w2: (n, d) posterior means; mean_features: φ̄ (d,), the average feature values of the
    query database. The paper divides by an undefined τ̄; we use the mean magnitude of the two
    average rewards (the usual percentage difference). A zero denominator gives NaN.
    """
    r1 = np.asarray(w1, dtype=float) @ mean_features
    r2 = np.asarray(w2, dtype=float) @ mean_features
    scale = (np.abs(r1) + np.abs(r2)) / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(scale > 0, 100.0 * (r1 - r2) / scale, np.nan)


def kind_table(
    ratings: list[tuple[str, str, float]],
    kinds: tuple[str, ...] = KINDS,
    *,
    pooled: bool = False,
) -> tuple[list[str], np.ndarray]:
    """Participants × kinds table of mean ratings from ``(participant, variant, value)`` rows.

    Variants map to kinds by ``VARIANT_KIND`` (every mode's perturbed variant is "perturbed";
    ``pooled``: by ``POOLED_KIND``, every ŵ_j is "ŵ" too); only participants who rated every
    kind are kept (the test is within-subject). Returns the participant ids and the (n, K)
    table.
    """
    by = POOLED_KIND if pooled else VARIANT_KIND
    sums: dict[str, dict[str, list[float]]] = {}
    for pid, variant, value in ratings:
        kind = by.get(variant, variant)
        if kind in kinds:
            sums.setdefault(pid, {}).setdefault(kind, []).append(float(value))
    ids = [pid for pid, by in sums.items() if all(k in by for k in kinds)]
    table = np.array([[np.mean(sums[pid][k]) for k in kinds] for pid in ids]).reshape(
        -1, len(kinds)
    )
    return ids, table


def holm(pvalues: list[float]) -> list[float]:
    """Holm-Bonferroni adjusted p-values (step-down, monotone, capped at 1)."""
    m = len(pvalues)
    order = sorted(range(m), key=lambda i: pvalues[i])
    adjusted = [0.0] * m
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * pvalues[i]))
        adjusted[i] = running
    return adjusted


@dataclass
class PairTest:
    """A Wilcoxon signed-rank test of two kinds: statistic, raw and Holm-adjusted p."""

    a: str
    b: str
    statistic: float | None
    p: float | None
    p_holm: float | None = None


@dataclass
class WithinSubjectTest:
    """Friedman across kinds with Wilcoxon post-hoc pairs, or why it was not run."""

    n: int
    kinds: list[str]
    friedman_statistic: float | None = None
    friedman_p: float | None = None
    pairs: list[PairTest] = field(default_factory=list)
    message: str | None = None


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _wilcoxon(x: np.ndarray, y: np.ndarray) -> tuple[float | None, float | None]:
    if np.allclose(x, y):
        return 0.0, 1.0  # no difference at all: scipy refuses, the answer is "no evidence"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = stats.wilcoxon(x, y)
    return _finite(result.statistic), _finite(result.pvalue)


def friedman_wilcoxon(
    table: np.ndarray, kinds: tuple[str, ...] = KINDS, *, min_n: int = MIN_TEST_N
) -> WithinSubjectTest:
    """Friedman test over the columns of ``table`` (n participants × K kinds), then every
    pair by the Wilcoxon signed-rank test with Holm's correction; "needs ≥ N" when n < min_n."""
    n = int(table.shape[0])
    out = WithinSubjectTest(n=n, kinds=list(kinds))
    if n < min_n:
        out.message = f"needs ≥ {min_n} participants who rated every kind (have {n})"
        return out
    if np.allclose(table, table[:, :1]):
        out.friedman_statistic, out.friedman_p = 0.0, 1.0
    else:
        result = stats.friedmanchisquare(*table.T)
        out.friedman_statistic, out.friedman_p = _finite(result.statistic), _finite(result.pvalue)
    for i, j in itertools.combinations(range(len(kinds)), 2):
        statistic, p = _wilcoxon(table[:, i], table[:, j])
        out.pairs.append(PairTest(kinds[i], kinds[j], statistic, p))
    raw = [pair.p if pair.p is not None else 1.0 for pair in out.pairs]
    for pair, adjusted in zip(out.pairs, holm(raw), strict=True):
        pair.p_holm = adjusted
    return out


def rating_distribution(table: np.ndarray, kinds: tuple[str, ...] = KINDS) -> list[dict]:
    """Per kind: n, mean, standard deviation and box summary of the participants' ratings."""
    out = []
    for k, kind in enumerate(kinds):
        col = table[:, k] if table.size else np.array([])
        row: dict = {
            "kind": kind,
            "n": int(col.size),
            "values": col.tolist(),
            "mean": None,
            "sd": None,
            "box": None,
        }
        if col.size:
            sd = float(col.std(ddof=1)) if col.size > 1 else 0.0
            row.update(mean=float(col.mean()), sd=sd, box=box_summary(col))
        out.append(row)
    return out


# --- loader: the study's data as arrays (the only part that touches the database) -------------


def cohort_of(include_simulated: bool = False, cohort: Cohort | None = None) -> Cohort:
    """``cohort``, or the pre-issue-12 flag: real participants (and simulated ones when
    ``include_simulated``), exclusions respected."""
    if cohort is not None:
        return cohort
    return Cohort(kinds=("real", "simulated")) if include_simulated else REAL


def study_participants(
    *,
    session: Session,
    study: Study,
    include_simulated: bool = False,
    cohort: Cohort | None = None,
) -> list[Participant]:
    """Return the study's participants of ``cohort`` (default: real, not excluded; see
    ``cohort_of``), oldest first. Preview participants are never among them."""
    stmt = select(Participant).where(
        Participant.study_id == study.id, cohort_filter(cohort_of(include_simulated, cohort))
    )
    return list(session.scalars(stmt.order_by(Participant.created_at, Participant.id)))


def final_reward_weights(
    *, session: Session, study: Study, participants: list[Participant]
) -> tuple[list[str], np.ndarray]:
    """Ids and (n, k, d) ŵ of the participants whose posterior after the last query exists."""
    ids, weights, _ = final_posteriors(session=session, study=study, participants=participants)
    return ids, weights


def final_posteriors(
    *, session: Session, study: Study, participants: list[Participant]
) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Ids, (n, k, d) ŵ and (n,) naming certainty of the participants whose posterior after
    the last query exists: ŵ_j in the one naming the product reports
    (``posterior.mean_reward_weights``), the certainty that naming's posterior weight."""
    spec = config_of(study).model_spec()
    ids, weights, certainty = [], [], []
    for p in participants:
        last = learning_length(p, participant_config(p))
        row = snapshot_row(session=session, participant_id=p.id, iteration=last)
        if row is not None:
            ids.append(p.id)
            weights.append(post.mean_reward_weights(spec, row))
            certainty.append(snapshots.named(row, spec).certainty)
    w = np.array(weights).reshape(len(ids), spec.modes, spec.features)
    return ids, w, np.array(certainty, dtype=float)


def rating_rows(*, session: Session, participants: list[Participant]) -> list[tuple]:
    """``(participant id, variant, value)`` of every rating of ``participants``."""
    ids = [p.id for p in participants]
    if not ids:
        return []
    stmt = (
        select(RatingItem.participant_id, Rating.variant, Rating.value)
        .join(Rating, Rating.item_id == RatingItem.id)
        .where(RatingItem.participant_id.in_(ids))
    )
    return [tuple(row) for row in session.execute(stmt)]


def study_analysis(
    *,
    session: Session,
    study: Study,
    resources: LearningRuntime,
    include_simulated: bool = False,
    cohort: Cohort | None = None,
) -> dict:
    """Return the Section VII analysis of a study as plain data (the page's JSON twin), for
    ``cohort`` (default: real participants, exclusions respected), overall and per condition."""
    config = config_of(study)
    cohort = cohort_of(include_simulated, cohort)
    people = study_participants(session=session, study=study, cohort=cohort)
    ids, w, certainty = final_posteriors(session=session, study=study, participants=people)
    final_ids = set(ids)
    with_final = [p for p in people if p.id in final_ids]
    switching = final_evidence(session=session, participants=with_final, resources=resources)
    names = list(resources.query_db(config).feature_names)
    weights = {
        f"ŵ{j + 1}": [box_summary(w[:, j, i]) if len(ids) else None for i in range(len(names))]
        for j in range(config.modes)
    }
    points = {f"ŵ{j + 1}": w[:, j, :].T.tolist() for j in range(config.modes)}
    pct: list[float | None] = []
    if config.modes >= 2 and len(ids):
        phi = resources.query_db(config).features.mean(axis=(0, 1))
        pct = [_finite(x) for x in percentage_difference(w[:, 0], w[:, 1], phi)]
    rows = rating_rows(session=session, participants=people)
    labels = {p.id: p.external_id or p.id[:8] for p in people}
    ratings = rating_analysis(rows, config.modes)
    counting = {"session": session, "study_id": study.id, "kinds": cohort.kinds}
    return {
        "study": {"slug": study.slug, "name": study.name},
        "include_simulated": "simulated" in cohort.kinds,
        "cohort": {"kinds": list(cohort.kinds), "include_excluded": cohort.include_excluded},
        "features": names,
        "n_participants": len(people),
        **{f"n_{k}": v for k, v in completion_counts(**counting).items()},
        "n_with_posterior": len(ids),
        "reward_weights": {"boxes": weights, "points": points},
        "percentage_difference": [
            {"participant": labels[pid], "id": pid, "value": v}
            for pid, v in zip(ids, pct, strict=False)
        ],
        "naming_certainty": [
            {"participant": labels[pid], "id": pid, "value": float(c)}
            for pid, c in zip(ids, certainty, strict=True)
        ],
        "median_naming_certainty": _median([float(c) for c in certainty]),
        "switching": switching_counts(list(switching.values())),
        "ratings": ratings,
        "pooled_ratings": rating_analysis(rows, config.modes, pooled=True)
        if config.modes > 2
        else None,
        "by_condition": condition_results(
            session=session,
            people=people,
            conditions=[c["name"] for c in config.conditions],
            rows=rows,
            kinds=tuple(ratings["kinds"]),
            weights=dict(zip(ids, w.tolist(), strict=True)),
            certainty=dict(zip(ids, certainty.tolist(), strict=True)),
            switching=switching,
        ),
    }


def final_evidence(
    *, session: Session, participants: list[Participant], resources: LearningRuntime
) -> dict[str, float]:
    """Per participant whose learning ended, min(log BF against one mode, log BF against no
    switching) of their model evidence (``research.evidence``: computed and stored now for
    participants stored before it existed; commits ``session``)."""
    out = {}
    for p in participants:
        found = evidence.view(
            evidence.participant_evidence(session=session, participant=p, resources=resources)
        )
        if found is not None:
            out[p.id] = found["log_bf_switching"]
    return out


def switching_counts(log_bfs: list[float]) -> dict:
    """How many of the participants with model evidence favour switching at each threshold of
    ``THRESHOLDS`` (1 and 2.3 nats: odds ≈ 2.7 and 10), by min(log BF one mode, log BF no
    switching) ``log_bfs``."""
    return {
        "n": len(log_bfs),
        "thresholds": [
            {"threshold": t, "n_favour": sum(1 for b in log_bfs if b > t)} for t in THRESHOLDS
        ],
    }


def condition_results(
    *,
    session: Session,
    people: list[Participant],
    conditions: list[str],
    rows: list[tuple[str, str, float]],
    kinds: tuple[str, ...],
    weights: dict[str, list],
    certainty: dict[str, float] | None = None,
    switching: dict[str, float] | None = None,
) -> list[dict]:
    """Per between-subject condition (the configured ones, then any other stored; no
    conditions: one group "(none)"): participants, completed, with a final posterior, the
    mean ŵ_j and the median naming certainty (``certainty``: per participant), how many favour
    switching (``switching``: min log BF per participant, ``switching_counts``), ratings per
    kind (participant means, complete cases) and the median times."""
    certainty, switching = certainty or {}, switching or {}
    names = conditions + sorted({p.condition or "" for p in people} - set(conditions))
    excluded = excluded_ids(session, [p.id for p in people])
    out = []
    for name in names or [""]:
        mine = [p for p in people if (p.condition or "") == name]
        ids = {p.id for p in mine}
        rated_ids, table = kind_table([r for r in rows if r[0] in ids], kinds)
        finals = [weights[p.id] for p in mine if p.id in weights]
        totals = [
            (p.finished_at - p.created_at).total_seconds()
            for p in mine
            if p.phase == "done" and p.finished_at is not None
        ]
        out.append(
            {
                "condition": name or "(none)",
                "n_participants": len(mine),
                "n_completed": sum(1 for p in mine if is_completed(p, excluded=p.id in excluded)),
                "n_with_posterior": len(finals),
                "mean_reward_weights": np.mean(finals, axis=0).round(4).tolist()
                if finals
                else None,
                "median_naming_certainty": _median(
                    [certainty[p.id] for p in mine if p.id in certainty]
                ),
                "switching": switching_counts([switching[p.id] for p in mine if p.id in switching]),
                "n_rated": len(rated_ids),
                "ratings": rating_distribution(table, kinds),
                "median_seconds_total": _median(totals),
                "median_seconds_per_query": _median(query_durations(session, [p.id for p in mine])),
            }
        )
    return out


def excluded_ids(session: Session, ids: list[str]) -> set[str]:
    """Which of the participants ``ids`` are excluded."""
    if not ids:
        return set()
    stmt = select(Exclusion.participant_id).where(Exclusion.participant_id.in_(ids))
    return set(session.scalars(stmt))


def query_durations(session: Session, ids: list[str]) -> list[float]:
    """Seconds from showing sub-query 1 to the last answer of every fully answered query."""
    if not ids:
        return []
    rows = session.execute(
        select(
            ShownSubquery.participant_id,
            ShownSubquery.query_index,
            ShownSubquery.shown_at,
            ShownSubquery.answered_at,
        ).where(ShownSubquery.participant_id.in_(ids))
    ).all()
    spans: dict[tuple, list] = {}
    for pid, q, shown, answered in rows:
        span = spans.setdefault((pid, q), [None, None, True])
        span[0] = shown if span[0] is None else min(span[0], shown)
        span[2] = span[2] and answered is not None
        if answered is not None:
            span[1] = answered if span[1] is None else max(span[1], answered)
    return [(b - a).total_seconds() for a, b, done in spans.values() if done and b is not None]


def _median(values: list[float]) -> float | None:
    return statistics.median(values) if values else None


def rating_analysis(
    rows: list[tuple[str, str, float]], modes: int, *, pooled: bool = False
) -> dict:
    """Fig. 6 of a k-mode study as plain data: the kinds present, the participants who rated
    all of them, each kind's distribution and the Friedman / Wilcoxon-Holm test."""
    kinds = kinds_present(rows, modes, pooled=pooled)
    rated_ids, table = kind_table(rows, kinds, pooled=pooled)
    return {
        "n": len(rated_ids),
        "kinds": list(kinds),
        "distribution": rating_distribution(table, kinds),
        "test": asdict(friedman_wilcoxon(table, kinds)),
    }
