"""The dashboard's figures: SVG charts (``charts``) drawn from the pages' context objects."""

from __future__ import annotations

import re

from app.web.admin import charts
from app.web.admin.charts import BoxStats

_GROUP = re.compile(r"(w|alpha)(\d+)")
_SYMBOL = {"w": "ŵ", "alpha": "α"}


def group_label(group: str) -> str:
    """The label of a posterior group or rating variant: "w3" → "ŵ3", "alpha2" → "α2", any
    mode j; other names ("b1", "random") unchanged."""
    found = _GROUP.fullmatch(group)
    return f"{_SYMBOL[found[1]]}{found[2]}" if found else group


def _box(summary: dict | None) -> BoxStats | None:
    if not summary:
        return None
    return BoxStats(
        summary["low"], summary["q1"], summary["median"], summary["q3"], summary["high"]
    )


def participant_figures(context: dict) -> dict:
    """Posterior marginals (box per feature and histograms), means, the naming certainty and
    diagnostics per query."""
    features = context["features"]
    figures: dict = {"marginals": None, "histograms": {}, "means": [], "diagnostics": None}
    marginals = context["marginals"]
    if marginals:
        series = {group_label(g): [_box(c) for c in cs] for g, cs in marginals.items()}
        figures["marginals"] = charts.box_plot(
            features,
            series,
            title=f"Posterior after {context['iteration']} queries: 5-25-50-75-95 % per feature",
            y_label="weight",
            width=760,
        )
        for group, cells in marginals.items():
            figures["histograms"][group_label(group)] = [
                charts.histogram(
                    c["histogram"]["counts"],
                    c["histogram"]["edges"],
                    title=f"{group_label(group)} · {c['feature']}",
                    x_label=c["name"],
                    width=230,
                    height=150,
                )
                for c in cells
            ]
    means = context["posterior_means"]
    if len(means) > 1:
        x = [m["iteration"] for m in means]
        for group in means[0]:
            if group == "iteration":
                continue
            series = {f: [m[group][i] for m in means] for i, f in enumerate(features)}
            label = group_label(group)
            figures["means"].append(
                charts.line_chart(
                    x, series, title=f"Posterior mean of {label}", x_label="queries answered",
                    width=560,
                )
            )  # fmt: skip
    naming = context.get("naming_certainty") or []
    figures["naming"] = None
    if len(naming) > 1 and context["study"].get("modes", 1) > 1:
        figures["naming"] = charts.line_chart(
            [n["iteration"] for n in naming],
            {"naming certainty": [n["certainty"] for n in naming]},
            title="Naming certainty: the posterior weight of the reported naming of the modes",
            x_label="queries answered",
            width=560,
        )
    diagnostics = context["diagnostics"]
    if diagnostics:
        x = [d["iteration"] for d in diagnostics]
        series = {
            "R̂": [d["rhat"] for d in diagnostics],
            "ESS / M": [(d["ess"] or 0) / d["n_samples"] for d in diagnostics],
            "acceptance": [d["acceptance"] for d in diagnostics],
        }
        figures["diagnostics"] = charts.line_chart(
            x, series, title="Sampler diagnostics", x_label="queries answered", width=560
        )
    return figures


def analysis_figures(context: dict) -> dict:
    """Fig. 5a (ŵ per feature), Fig. 5b (percentage differences), Fig. 6 (ratings per kind)."""
    figures: dict = {"weights": None, "percentage": None}
    weights = context["reward_weights"]
    if context["n_with_posterior"]:
        series = {name: [_box(b) for b in boxes] for name, boxes in weights["boxes"].items()}
        figures["weights"] = charts.box_plot(
            context["features"],
            series,
            points=weights["points"],
            title=f"{_modes_in_words(list(series))} across participants per feature (Fig. 5a)",
            y_label="weight",
            width=760,
            height=300,
        )
    pct = context["percentage_difference"]
    if pct:
        figures["percentage"] = charts.bar_chart(
            [row["participant"] for row in pct],
            [row["value"] if row["value"] is not None else float("nan") for row in pct],
            title="Percentage difference of average reward, ŵ1 vs ŵ2 (Fig. 5b)",
            y_label="%",
            width=max(360, 60 * len(pct) + 80),
        )
    figures["ratings"], figures["rating_means"] = _rating_figures(context["ratings"])
    figures["condition_ratings"] = condition_rating_figure(context)
    pooled = context.get("pooled_ratings")
    figures["pooled_ratings"], figures["pooled_rating_means"] = _rating_figures(
        pooled, " (modes pooled)"
    )
    return figures


def _modes_in_words(names: list[str]) -> str:
    """ "ŵ1", "ŵ1 and ŵ2", "ŵ1 … ŵ3": the learned modes a figure shows."""
    if len(names) <= 2:
        return " and ".join(names)
    return f"{names[0]} … {names[-1]}"


def _rating_figures(ratings: dict | None, suffix: str = "") -> tuple[str | None, str | None]:
    """Fig. 6 for the kinds of ``ratings`` (box plot of participant means; mean ± SD)."""
    if not ratings or not ratings["n"]:
        return None, None
    rows = ratings["distribution"]
    kinds = [r["kind"] for r in rows]
    boxes = charts.box_plot(
        kinds,
        {"rating": [_box(r.get("box")) for r in rows]},
        points={"rating": [r["values"] for r in rows]},
        title=f"Ratings per trajectory kind (Fig. 6){suffix}, participant means",
        y_label="rating (1-7)",
        width=max(560, 80 * len(kinds) + 120),
    )
    means = charts.bar_chart(
        kinds,
        [r.get("mean", float("nan")) for r in rows],
        errors=[r.get("sd", 0.0) for r in rows],
        title=f"Mean rating ± SD per kind{suffix}",
        y_label="rating (1-7)",
        width=max(480, 60 * len(kinds) + 80),
    )
    return boxes, means


def condition_rating_figure(context: dict) -> str | None:
    """Participant-mean ratings per kind, one box series per condition (two or more)."""
    groups = [c for c in context.get("by_condition") or [] if c["n_rated"]]
    if len(groups) < 2:
        return None
    kinds = context["ratings"]["kinds"]
    return charts.box_plot(
        kinds,
        {c["condition"]: [_box(r.get("box")) for r in c["ratings"]] for c in groups},
        points={c["condition"]: [r["values"] for r in c["ratings"]] for c in groups},
        title="Ratings per trajectory kind and condition, participant means",
        y_label="rating (1-7)",
        width=max(560, 110 * len(kinds) + 160),
    )
