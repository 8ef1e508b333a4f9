"""Known-answer tests of the Section VII analysis and of the SVG charts."""

from __future__ import annotations

import itertools
import xml.etree.ElementTree as ET
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from app.study.config import StudyConfig
from app.study.errors import BadInputError
from app.study.research import analysis
from app.web.admin import charts, forms
from app.web.admin.forms import config_from_form

SVG = "{http://www.w3.org/2000/svg}"

# 8 participants × 4 kinds (ŵ1, ŵ2, perturbed, random), made by hand.
TABLE = np.array(
    [
        [6, 6, 4, 2],
        [7, 5, 5, 1],
        [5, 6, 3, 3],
        [6, 7, 4, 2],
        [7, 6, 2, 1],
        [5, 5, 4, 3],
        [6, 4, 5, 2],
        [4, 6, 3, 1],
    ],
    dtype=float,
)


def test_friedman_and_wilcoxon_equal_scipy_with_holm() -> None:
    result = analysis.friedman_wilcoxon(TABLE)
    expected = stats.friedmanchisquare(*TABLE.T)
    assert result.n == 8
    assert result.friedman_statistic == pytest.approx(expected.statistic)
    assert result.friedman_p == pytest.approx(expected.pvalue)
    pairs = list(itertools.combinations(range(4), 2))
    raw = [stats.wilcoxon(TABLE[:, i], TABLE[:, j]).pvalue for i, j in pairs]
    assert [(p.a, p.b) for p in result.pairs] == [
        (analysis.KINDS[i], analysis.KINDS[j]) for i, j in pairs
    ]
    assert [p.p for p in result.pairs] == pytest.approx(raw)
    # Holm by hand: sort, multiply by (m - rank), running maximum, cap at 1.
    order = np.argsort(raw)
    holm = np.empty(6)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (6 - rank) * raw[i]))
        holm[i] = running
    assert [p.p_holm for p in result.pairs] == pytest.approx(holm)
    assert result.friedman_p < 0.01  # ŵ ratings clearly above random in this table


def test_holm_known_values() -> None:
    assert analysis.holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert analysis.holm([0.5, 0.9]) == pytest.approx([1.0, 1.0])


def test_small_n_says_what_it_needs_instead_of_crashing() -> None:
    result = analysis.friedman_wilcoxon(TABLE[:3])
    assert result.friedman_p is None and result.pairs == []
    assert "needs ≥ 5" in result.message and "have 3" in result.message
    empty = analysis.friedman_wilcoxon(np.empty((0, 4)))
    assert empty.n == 0 and "needs" in empty.message


def test_identical_ratings_give_no_evidence_not_an_error() -> None:
    result = analysis.friedman_wilcoxon(np.full((6, 4), 4.0))
    assert result.friedman_p == 1.0
    assert all(p.p == 1.0 and p.p_holm == 1.0 for p in result.pairs)


def test_kind_table_pools_perturbed_and_keeps_complete_participants() -> None:
    rows = [
        ("a", "w1", 6), ("a", "w2", 5), ("a", "w1_perturbed", 4), ("a", "w2_perturbed", 2),
        ("a", "random", 1), ("a", "w1", 4),
        ("b", "w1", 7), ("b", "w2", 7),  # no perturbed or random: dropped
    ]  # fmt: skip
    ids, table = analysis.kind_table(rows)
    assert ids == ["a"]
    assert table.tolist() == [[5.0, 5.0, 3.0, 1.0]]


def test_percentage_difference_hand_computed() -> None:
    phi = np.array([1.0, 2.0, 0.0, 0.0, 0.0])
    w1 = np.array([[1.0, 1.0, 0, 0, 0], [0.0, 1.0, 0, 0, 0], [0.0, 0.0, 1, 0, 0]])
    w2 = np.array([[1.0, 0.5, 0, 0, 0], [0.0, 1.0, 0, 0, 0], [0.0, 0.0, 2, 0, 0]])
    # rewards: (3, 2) → 100·1/2.5 = 40; (2, 2) → 0; (0, 0) → undefined
    out = analysis.percentage_difference(w1, w2, phi)
    assert out[0] == pytest.approx(40.0)
    assert out[1] == pytest.approx(0.0)
    assert np.isnan(out[2])
    # antisymmetric in (ŵ1, ŵ2)
    assert analysis.percentage_difference(w2, w1, phi)[0] == pytest.approx(-40.0)


def test_weighted_quantiles_match_unweighted_and_follow_weights() -> None:
    values = np.arange(1.0, 6.0)
    assert analysis.weighted_quantiles(values, None, [0.5]) == pytest.approx([3.0])
    heavy = np.array([0.0, 0.0, 0.0, 0.0, 1.0])
    assert analysis.weighted_quantiles(values, heavy, [0.5]) == pytest.approx([5.0])
    box = analysis.box_summary(values)
    assert box["low"] <= box["q1"] <= box["median"] <= box["q3"] <= box["high"]
    assert box["mean"] == 3.0


def _parse(svg: str) -> ET.Element:
    root = ET.fromstring(svg)
    assert root.tag == f"{SVG}svg"
    assert all("style" not in el.attrib for el in root.iter())
    assert not list(root.iter(f"{SVG}script"))
    return root


def test_charts_are_well_formed_svg() -> None:
    box = charts.BoxStats(-1.0, -0.5, 0.0, 0.5, 1.0)
    svgs = [
        charts.histogram([1, 3, 2], [0, 1, 2, 3], title="h", x_label="x"),
        charts.box_plot(["a", "b"], {"s1": [box, None], "s2": [box, box]}, title="b",
                        points={"s1": [[0.1, 0.2], []], "s2": [[], [0.3]]}),
        charts.bar_chart(["p1", "p2", "p3"], [10.0, -5.0, float("nan")], errors=[1, 2, 0],
                         title="bars"),
        charts.line_chart([0, 1, 2], {"r": [1.0, None, 1.2], "e": [0.5, 0.6, 0.7]}, title="l"),
        charts.box_plot([], {}, title="empty"),
        charts.line_chart([], {}, title="empty"),
    ]  # fmt: skip
    for svg in svgs:
        _parse(svg)
    bars = _parse(svgs[2])
    assert len([r for r in bars.iter(f"{SVG}rect")]) == 2  # the NaN bar is left out
    boxes = _parse(svgs[1])
    assert len(list(boxes.iter(f"{SVG}circle"))) == 3


def test_chart_labels_are_escaped() -> None:
    evil = '<script>alert("x")</script>'
    svg = charts.bar_chart([evil], [1.0], title=evil, y_label=evil)
    root = _parse(svg)
    assert "<script>" not in svg
    texts = [t.text for t in root.iter(f"{SVG}text")] + [root.find(f"{SVG}title").text]
    assert evil in texts  # shown as text, not markup
    hist = charts.histogram([1], [0, 1], title=evil, x_label=evil)
    assert "<script>" not in hist and _parse(hist) is not None


def test_histogram_rejects_mismatched_edges() -> None:
    with pytest.raises(ValueError, match="edges"):
        charts.histogram([1, 2], [0, 1], title="bad")


def test_study_form_parses_conditions_and_matrix_and_maps_messages() -> None:
    values = {
        "modes": "2", "subqueries": "2", "n_queries": "3", "n_ratings": "0", "samples": "200",
        "planner_restarts": "1", "practice_query": "0", "example_query": "1",
        "acquisition": "volume", "transition_prior": "matrix",
        "transition_matrix": "0.9 0.1\n0.2, 0.8", "condition_name_0": "active",
        "condition_name_1": "random", "condition_acquisition_1": "random",
        "condition_n_queries_1": "x",
    }  # fmt: skip
    config = config_from_form(values)
    assert config["transition_prior"] == [[0.9, 0.1], [0.2, 0.8]]
    assert config["conditions"] == [
        {"name": "active"},
        {"name": "random", "acquisition": "random", "n_queries": "x"},  # as typed: checked later
    ]
    assert config["prior_from"] is None
    with pytest.raises(BadInputError) as caught:
        StudyConfig(**{k: config[k] for k in ("conditions", "transition_prior")}).validate()
    assert caught.value.field == "conditions" and "Hierarchical queries N" in caught.value.detail


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"modes": 7}, "modes"),
        ({"transition_prior": [[0.5, 0.6], [0.5, 0.5]]}, "transition_prior"),
        ({"conditions": [{"name": "x", "samples": 10}]}, "conditions"),
        ({"samples": 202}, "samples"),
        ({"redirect_url": "ftp://x"}, "redirect_url"),
    ],
)
def test_a_service_error_names_the_field_the_form_marks(changes, field) -> None:
    """The form marks the field a study error carries (no parsing of its message)."""
    with pytest.raises(BadInputError) as caught:
        replace(StudyConfig(), **changes).validate()
    assert caught.value.field == field
    context = forms._failed(None, {}, caught.value)
    (problem,) = [e.problem for e in caught.value.errors]
    assert context["errors"] == {field: problem} and context["message"] is None


def test_rating_distribution_without_ratings_has_explicit_empty_summaries():
    """A study with answers but no ratings yet: every summary is None, never missing (the
    analysis page formats them; a missing key broke it)."""
    rows = analysis.rating_distribution(np.zeros((0, len(analysis.KINDS))))
    assert [r["kind"] for r in rows] == list(analysis.KINDS)
    assert all(
        r["n"] == 0 and r["mean"] is None and r["sd"] is None and r["box"] is None for r in rows
    )
    import jinja2

    templates = Path(__file__).resolve().parents[2] / "templates"
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(templates), autoescape=True)
    macros = env.get_template("admin/macros.html").module
    assert str(macros.num(rows[0]["mean"])).strip() == "–"


# --- k = 3 modes: ŵ1 … ŵ3, every perturbed variant pooled, random (issue 16 item 3) ---------

# 7 participants × 5 kinds (ŵ1, ŵ2, ŵ3, perturbed, random), made by hand.
TABLE3 = np.array(
    [
        [6, 5, 6, 4, 2],
        [7, 6, 5, 4, 1],
        [5, 6, 6, 3, 3],
        [6, 7, 5, 4, 2],
        [7, 5, 6, 2, 1],
        [5, 5, 4, 4, 3],
        [6, 4, 7, 5, 2],
    ],
    dtype=float,
)
KINDS3 = ("ŵ1", "ŵ2", "ŵ3", "perturbed", "random")
VARIANTS3 = ("w1", "w2", "w3", "perturbed", "random")


def rows_of(table: np.ndarray) -> list[tuple[str, str, float]]:
    """Rating rows that give ``table``: the perturbed column split over the three modes'
    perturbed variants (mean preserved), the other kinds rated once."""
    rows = []
    for i, ratings in enumerate(table):
        pid = f"p{i}"
        for variant, value in zip(VARIANTS3, ratings, strict=True):
            if variant == "perturbed":
                rows += [(pid, f"w{j}_perturbed", value + d) for j, d in ((1, -1), (2, 0), (3, 1))]
            else:
                rows.append((pid, variant, value))
    return rows


def test_the_kinds_of_a_k_mode_study():
    assert analysis.mode_kinds(2) == analysis.KINDS == ("ŵ1", "ŵ2", "perturbed", "random")
    assert analysis.mode_kinds(3) == KINDS3
    assert analysis.mode_kinds(1) == ("ŵ1", "perturbed", "random")
    assert analysis.VARIANT_KIND["w6_perturbed"] == "perturbed"
    assert analysis.VARIANT_KIND["w5"] == "ŵ5"


def test_k3_kind_table_pools_the_three_perturbed_variants():
    ids, table = analysis.kind_table(rows_of(TABLE3), KINDS3)
    assert ids == [f"p{i}" for i in range(7)]
    assert table.tolist() == TABLE3.tolist()
    incomplete = [r for r in rows_of(TABLE3) if not (r[0] == "p0" and r[1] == "w3")]
    ids, table = analysis.kind_table(incomplete, KINDS3)
    assert ids == [f"p{i}" for i in range(1, 7)]  # p0 never rated ŵ3: not within-subject


def test_k3_friedman_over_five_kinds_equals_scipy_with_holm_over_ten_pairs() -> None:
    kinds = analysis.kinds_present(rows_of(TABLE3), 3)
    assert kinds == KINDS3
    result = analysis.friedman_wilcoxon(analysis.kind_table(rows_of(TABLE3), kinds)[1], kinds)
    expected = stats.friedmanchisquare(*TABLE3.T)
    assert result.n == 7 and result.kinds == list(KINDS3)
    assert result.friedman_statistic == pytest.approx(expected.statistic)
    assert result.friedman_p == pytest.approx(expected.pvalue)
    pairs = list(itertools.combinations(range(5), 2))
    assert [(p.a, p.b) for p in result.pairs] == [(KINDS3[i], KINDS3[j]) for i, j in pairs]
    raw = [stats.wilcoxon(TABLE3[:, i], TABLE3[:, j]).pvalue for i, j in pairs]
    assert [p.p for p in result.pairs] == pytest.approx(raw)
    assert [p.p_holm for p in result.pairs] == pytest.approx(analysis.holm(raw))
    assert min(p.p_holm for p in result.pairs) == pytest.approx(min(1.0, 10 * min(raw)))
    assert result.friedman_p < 0.01


def test_the_test_runs_over_the_kinds_present():
    """Items showing a subset of the modes (``rating_modes``): only the kinds rated count."""
    rows = [r for r in rows_of(TABLE3) if r[1] not in ("w2", "w2_perturbed")]
    kinds = analysis.kinds_present(rows, 3)
    assert kinds == ("ŵ1", "ŵ3", "perturbed", "random")
    out = analysis.rating_analysis(rows, 3)
    assert out["kinds"] == list(kinds) and out["n"] == 7
    assert [r["kind"] for r in out["distribution"]] == list(kinds)
    assert len(out["test"]["pairs"]) == 6
    assert analysis.kinds_present([], 3) == KINDS3  # nothing rated yet: every kind, empty


def test_pooled_kinds_keep_participants_who_rated_different_modes():
    rows = [
        ("a", "w1", 6), ("a", "w1_perturbed", 4), ("a", "random", 2),
        ("b", "w3", 5), ("b", "w3", 7), ("b", "w3_perturbed", 3), ("b", "random", 1),
    ]  # fmt: skip
    assert analysis.kind_table(rows, KINDS3)[0] == []
    assert analysis.kinds_present(rows, 3, pooled=True) == analysis.POOLED_KINDS
    ids, table = analysis.kind_table(rows, analysis.POOLED_KINDS, pooled=True)
    assert ids == ["a", "b"] and table.tolist() == [[6, 4, 2], [6, 3, 1]]
    out = analysis.rating_analysis(rows, 3, pooled=True)
    assert out["kinds"] == ["ŵ", "perturbed", "random"] and "needs ≥ 5" in out["test"]["message"]


def test_k3_figures_label_every_mode() -> None:
    from app.web.admin.figures import analysis_figures, group_label

    assert group_label("w3") == "ŵ3"
    assert group_label("w6") == "ŵ6"
    assert group_label("alpha4") == "α4"
    assert group_label("random") == "random"
    rows = rows_of(TABLE3)
    box = analysis.box_summary(np.array([0.0, 1.0, 2.0]))
    context = {
        "features": ["a", "b"],
        "n_with_posterior": 3,
        "reward_weights": {
            "boxes": {f"ŵ{j}": [box, box] for j in (1, 2, 3)},
            "points": {f"ŵ{j}": [[0.0, 1.0, 2.0], [0.0, 1.0, 2.0]] for j in (1, 2, 3)},
        },
        "percentage_difference": [],
        "ratings": analysis.rating_analysis(rows, 3),
        "pooled_ratings": analysis.rating_analysis(rows, 3, pooled=True),
    }
    figures = analysis_figures(context)
    assert "ŵ1 … ŵ3 across participants" in figures["weights"]
    texts = [t.text for t in _parse(figures["ratings"]).iter(f"{SVG}text")]
    assert all(kind in texts for kind in KINDS3)
    pooled = [t.text for t in _parse(figures["pooled_ratings"]).iter(f"{SVG}text")]
    assert all(kind in pooled for kind in analysis.POOLED_KINDS)
    assert _parse(figures["rating_means"]) is not None and figures["percentage"] is None
