"""The dashboard's figures: SVG charts (``charts``) drawn from the pages' context objects."""

from __future__ import annotations

from app.web import charts
from app.web.charts import BoxStats

GROUP_LABELS = {"w1": "ŵ1", "w2": "ŵ2", "w3": "ŵ3", "alpha1": "α1", "alpha2": "α2"}


def _box(summary: dict | None) -> BoxStats | None:
    if not summary:
        return None
    return BoxStats(
        summary["low"], summary["q1"], summary["median"], summary["q3"], summary["high"]
    )


def participant_figures(context: dict) -> dict:
    """Posterior marginals (box per feature and histograms), means and diagnostics per query."""
    features = context["features"]
    figures: dict = {"marginals": None, "histograms": {}, "means": [], "diagnostics": None}
    marginals = context["marginals"]
    if marginals:
        series = {GROUP_LABELS.get(g, g): [_box(c) for c in cs] for g, cs in marginals.items()}
        figures["marginals"] = charts.box_plot(
            features,
            series,
            title=f"Posterior after {context['iteration']} queries: 5-25-50-75-95 % per feature",
            y_label="weight",
            width=760,
        )
        for group, cells in marginals.items():
            figures["histograms"][GROUP_LABELS.get(group, group)] = [
                charts.histogram(
                    c["histogram"]["counts"],
                    c["histogram"]["edges"],
                    title=f"{GROUP_LABELS.get(group, group)} · {c['feature']}",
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
            label = GROUP_LABELS.get(group, group)
            figures["means"].append(
                charts.line_chart(
                    x, series, title=f"Posterior mean of {label}", x_label="queries answered",
                    width=560,
                )
            )  # fmt: skip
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
    figures: dict = {"weights": None, "percentage": None, "ratings": None, "rating_means": None}
    weights = context["reward_weights"]
    if context["n_with_posterior"]:
        series = {name: [_box(b) for b in boxes] for name, boxes in weights["boxes"].items()}
        figures["weights"] = charts.box_plot(
            context["features"],
            series,
            points=weights["points"],
            title="ŵ1 and ŵ2 across participants per feature (Fig. 5a)",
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
    rows = context["ratings"]["distribution"]
    if context["ratings"]["n"]:
        figures["ratings"] = charts.box_plot(
            [r["kind"] for r in rows],
            {"rating": [_box(r.get("box")) for r in rows]},
            points={"rating": [r["values"] for r in rows]},
            title="Ratings per trajectory kind (Fig. 6), participant means",
            y_label="rating (1-7)",
            width=560,
        )
        figures["rating_means"] = charts.bar_chart(
            [r["kind"] for r in rows],
            [r.get("mean", float("nan")) for r in rows],
            errors=[r.get("sd", 0.0) for r in rows],
            title="Mean rating ± SD per kind",
            y_label="rating (1-7)",
        )
    return figures
