"""The quality report of a query database: credibility, feature spread, option differences.

``database_report(db)`` re-simulates every query (in chunks) and returns a JSON-able dict:

- ``quality``: ``quality.summary`` over all segments (on the asphalt, on the road, heading
  beyond 30° / 45°, overlaps, min ego–env gap quantiles, environment car on the road);
- ``manoeuvres`` / ``families``: counts;
- ``feature_spread``: per feature, the raw standard deviation and scaled quantiles;
- ``option_difference``: over all sub-queries, quantiles of the scaled distance
  ‖Δφ / std‖ (``option_distance``) and, per feature, of |Δφ_scaled| and the share above 0.5.

``markdown(report)`` formats it; ``summary_lines(report)`` gives the short form printed by
``rdyn build-queries``.
"""

from __future__ import annotations

import numpy as np

from app.driving.quality import quantiles, segment_quality, summary
from app.driving.sampling import MANOEUVRES
from app.driving.scenarios import FAMILIES
from app.driving.tree import simulate_tree

CHUNK = 1000


def database_quality(db) -> dict[str, np.ndarray]:
    """``segment_quality`` of every segment of ``db`` (a ``QueryDatabase``), (N, nodes) arrays."""
    parts = []
    for lo in range(0, len(db), CHUNK):
        rows = slice(lo, min(lo + CHUNK, len(db)))
        tree = simulate_tree(
            db.scenarios.take(rows),
            db.controls[rows].astype(np.float64),
            db.subqueries,
            keep_states=True,
        )
        parts.append(segment_quality(tree.ego_states, tree.env_states))
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def option_differences(db) -> dict:
    """Distribution of the differences between the two options of every sub-query."""
    parents = np.arange((db.n_nodes - 1) // 2)
    a, b = db.features[:, 2 * parents + 1], db.features[:, 2 * parents + 2]
    diff = np.abs(a - b).reshape(-1, a.shape[-1])
    return {
        "pairs": int(diff.shape[0]),
        "distance": quantiles(np.linalg.norm(diff, axis=-1)),
        "per_feature": {
            name: {**quantiles(diff[:, i], (0.25, 0.5, 0.75, 0.95)),
                   "share_above_0.5": float((diff[:, i] > 0.5).mean())}
            for i, name in enumerate(db.feature_names)
        },
    }  # fmt: skip


def feature_spread(db) -> dict:
    """Per feature: raw mean and std (the scaling) and quantiles of the scaled values."""
    return {
        name: {
            "raw_mean": float(db.feature_mean[i]),
            "raw_std": float(db.feature_std[i]),
            "scaled": quantiles(db.features[..., i], (0.0, 0.05, 0.5, 0.95, 1.0)),
        }
        for i, name in enumerate(db.feature_names)
    }


def database_report(db) -> dict:
    """The full report of one ``QueryDatabase`` (module docstring)."""
    q = database_quality(db)
    drift = db.manoeuvre == MANOEUVRES.index("drift_shoulder")
    counts = np.bincount(db.manoeuvre.ravel(), minlength=len(MANOEUVRES))
    families = np.bincount(db.family, minlength=len(FAMILIES))
    return {
        "database": {
            "queries": len(db),
            "subqueries": db.subqueries,
            "segments_per_query": db.n_nodes,
            "seed": db.seed,
            "checksum": db.checksum,
            "min_option_distance": db.min_option_distance,
            "drift_fraction": db.drift_fraction,
        },
        "quality": summary(q, drift),
        "manoeuvres": {name: int(c) for name, c in zip(MANOEUVRES, counts, strict=True)},
        "families": {name: int(c) for name, c in zip(FAMILIES, families, strict=True)},
        "feature_spread": feature_spread(db),
        "option_difference": option_differences(db),
    }


def _pct(x: float) -> str:
    return f"{100 * x:.2f} %"


def summary_lines(report: dict) -> list[str]:
    """A few lines with the headline figures of ``report``."""
    q = report["quality"]
    gap, dist = q["min_gap"], report["option_difference"]["distance"]
    spread = ", ".join(f"{k} {v['raw_std']:.3g}" for k, v in report["feature_spread"].items())
    unlabelled = _pct(q["on_asphalt_unlabelled"])
    return [
        f"segments fully on the asphalt: {_pct(q['on_asphalt'])} "
        f"({q['labelled_drifts']} labelled shoulder drifts; unlabelled {unlabelled}); "
        f"on the road: {_pct(q['on_road'])}",
        f"heading beyond 30°: {_pct(q['heading_over_30'])}, "
        f"beyond 45°: {_pct(q['heading_over_45'])} (max {q['max_heading_deg']:.1f}°)",
        f"overlaps: {q['overlaps']}; min ego–env gap q1/q5/median: "
        f"{gap['q1']:.3f} / {gap['q5']:.3f} / {gap['q50']:.3f} (min {gap['q0']:.3f})",
        f"feature std (raw): {spread}",
        f"option distance q5/median/q95: {dist['q5']:.2f} / {dist['q50']:.2f} / {dist['q95']:.2f}",
    ]


def markdown(report: dict) -> str:
    """The report as a Markdown page."""
    d, q = report["database"], report["quality"]
    lines = [
        "# Query database report",
        "",
        f"{d['queries']} queries, s = {d['subqueries']} ({d['segments_per_query']} segments each), "
        f"seed {d['seed']}, checksum `{d['checksum']}`.",
        "",
        "## Credibility",
        "",
        "| measure | value |",
        "|---|---|",
        f"| segments | {q['segments']} |",
        f"| fully on the asphalt | {_pct(q['on_asphalt'])} |",
        f"| labelled shoulder drifts | {q['labelled_drifts']} |",
        f"| unlabelled segments fully on the asphalt | {_pct(q['on_asphalt_unlabelled'])} |",
        f"| on the road (asphalt or shoulder) | {_pct(q['on_road'])} |",
        f"| any heading beyond 30° | {_pct(q['heading_over_30'])} |",
        f"| any heading beyond 45° | {_pct(q['heading_over_45'])} |",
        f"| largest heading deviation | {q['max_heading_deg']:.1f}° |",
        f"| segments with an overlap | {q['overlaps']} |",
        f"| environment car on the road | {_pct(q['env_on_road'])} |",
        "",
        "Minimum ego–environment-car footprint gap per segment (road units; a lane is 0.17):",
        "",
        _quantile_table(q["min_gap"]),
        "",
        "## Manoeuvres and families",
        "",
        "| manoeuvre | segments |",
        "|---|---|",
        *(f"| {k} | {v} |" for k, v in report["manoeuvres"].items()),
        "",
        "| environment-car family | queries |",
        "|---|---|",
        *(f"| {k} | {v} |" for k, v in report["families"].items()),
        "",
        "## Feature spread",
        "",
        "| feature | raw mean | raw std | scaled q5 | median | q95 | max |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, f in report["feature_spread"].items():
        s = f["scaled"]
        lines.append(
            f"| {name} | {f['raw_mean']:.4g} | {f['raw_std']:.4g} | {s['q5']:.2f} | "
            f"{s['q50']:.2f} | {s['q95']:.2f} | {s['q100']:.2f} |"
        )
    o = report["option_difference"]
    lines += [
        "",
        "## Option differences",
        "",
        f"Scaled distance ‖Δφ / std‖ between the two options of each of {o['pairs']} sub-queries:",
        "",
        _quantile_table(o["distance"]),
        "",
        "| feature | \\|Δφ\\| q25 | median | q75 | q95 | share > 0.5 |",
        "|---|---|---|---|---|---|",
    ]
    for name, f in o["per_feature"].items():
        lines.append(
            f"| {name} | {f['q25']:.2f} | {f['q50']:.2f} | {f['q75']:.2f} | {f['q95']:.2f} | "
            f"{_pct(f['share_above_0.5'])} |"
        )
    return "\n".join(lines) + "\n"


def _quantile_table(qs: dict) -> str:
    head = "| " + " | ".join(qs) + " |"
    rule = "|" + "---|" * len(qs)
    return "\n".join([head, rule, "| " + " | ".join(f"{v:.3f}" for v in qs.values()) + " |"])
