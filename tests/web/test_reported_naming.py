"""The modes in one naming (issue 29 item 1) through the server, on a real database file: a
participant's stored final posterior is made to hold two namings of the same learned modes (as
a posterior does when the answers leave open which mode is which), and every per-mode figure
the server reports or uses — the summary, posteriors and sub-query exports, the Psych-DS
package, the posterior API, the participant page, the analysis and the ŵ_j a rating item is
planned with — is of the aligned modes, not a blend of them, with the posterior weight of the
reported naming beside it. A posterior in one naming reports what it reported before."""

from __future__ import annotations

import csv
import io
import zipfile

import numpy as np
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.core.model import ModelSpec, unpack
from app.core.naming import relabel_samples
from app.core.users import draw_ground_truth
from app.driving.features import FEATURE_NAMES
from app.driving.rating import unit_scale
from app.study import learning
from app.study.config import config_of, participant_config
from app.study.learning import posterior as post
from app.study.learning import snapshots, steps
from app.study.learning.runtime import LearningRuntime
from app.study.models import Participant as ParticipantRow
from app.study.models import PosteriorSnapshot, Study
from app.study.research import exports, psychds
from tests.web.helpers import ADMIN, SLUG, Participant, logged_in

M = 200  # the test study's samples
SHARE = 0.7  # the posterior weight of the naming the server should report
FIRST_ALPHA = 10  # α1[0] in the k = 2, d = 5 layout (w1, w2, α1): the label-order component


def two_namings(spec: ModelSpec, seed: int, both: bool = True) -> tuple[np.ndarray, ...]:
    """Samples (M, P) and weights (M,) of a posterior that holds the truth's modes under both
    namings (``both``; else only the first), every sample in the prior's label order
    (α1[0] > 0, poorly determined), and the truth. The first 140 samples carry ``SHARE`` of
    the weight."""
    rng = np.random.default_rng(seed)
    truth = draw_ground_truth(spec, rng)
    n_a = int(M * SHARE)
    cloud = truth + 0.03 * rng.standard_normal((M, spec.n_params))
    cloud[:, FIRST_ALPHA] = rng.uniform(0.0, 0.1, M)
    if both:
        cloud[n_a:] = relabel_samples(cloud[n_a:], spec, (1, 0))
        cloud[n_a:, FIRST_ALPHA] = rng.uniform(0.0, 0.1, M - n_a)  # still label-ordered
    raw = rng.uniform(0.5, 1.5, M)
    weights = np.concatenate([raw[:n_a] / raw[:n_a].sum() * SHARE, raw[n_a:] / raw[n_a:].sum()])
    weights[n_a:] *= 1 - SHARE
    truth[FIRST_ALPHA] = 0.05
    return cloud.astype("<f4").astype(float), weights / weights.sum(), truth


@pytest.fixture
def stored(make_env):  # noqa: ANN001, ANN201
    """A study of one query whose finished participant's final snapshot holds two namings."""
    return finished_with(make_env, both=True)


def finished_with(make_env, *, both: bool) -> dict:  # noqa: ANN001
    env = make_env(n_queries=1, n_ratings=0)
    p = Participant(env.client(), "P-naming")
    p.to_learning()
    for choice in "AB":
        state = p.answer_current(choice)
    assert state["phase"] == "done", state
    with Session(env.engine) as session:
        spec = config_of(session.scalars(select(Study).where(Study.slug == SLUG)).one())
        spec = spec.model_spec()
        samples, weights, truth = two_namings(spec, seed=5, both=both)
        snap = session.scalars(
            select(PosteriorSnapshot).where(
                PosteriorSnapshot.participant_id == p.id, PosteriorSnapshot.iteration == 1
            )
        ).one()
        snap.samples = samples.astype("<f4").tobytes()
        snap.weights = weights.astype("<f8").tobytes()
        session.commit()
    names = exports.named_parameters(spec.parameter_names(), list(FEATURE_NAMES))
    plain = weights @ samples
    return {
        "env": env,
        "id": p.id,
        "spec": spec,
        "truth": truth,
        "samples": samples,
        "weights": weights,
        "plain": plain,
        "names": names,
    }


def fetch(env, name: str) -> list[dict]:  # noqa: ANN001
    response = env.client().get(f"/api/v1/admin/studies/{SLUG}/export/{name}", headers=ADMIN)
    assert response.status_code == 200, response.text
    return response.json()


def w_of(spec: ModelSpec, theta: np.ndarray) -> np.ndarray:
    return unpack(np.asarray(theta, dtype=float)[None], spec.modes, spec.features)[0][0]


def test_the_posterior_really_holds_two_namings(stored) -> None:  # noqa: ANN001
    """The fixture's plain mean is a blend: ŵ1 is far from either learned mode."""
    spec, truth, plain = stored["spec"], stored["truth"], stored["plain"]
    w_true, w_plain = w_of(spec, truth), w_of(spec, plain)
    assert np.linalg.norm(w_plain[0] - w_true[0]) > 0.2
    assert np.linalg.norm(w_plain[0] - w_true[1]) > 0.2


def test_the_exports_report_the_aligned_modes_and_the_naming_certainty(stored) -> None:  # noqa: ANN001
    env, spec, names, truth = stored["env"], stored["spec"], stored["names"], stored["truth"]
    [summary] = fetch(env, "summary.json")
    mean = np.array([summary[f"mean_{n}"] for n in names])
    sd = np.array([summary[f"sd_{n}"] for n in names])
    w_mean, w_true = w_of(spec, mean), w_of(spec, truth)
    np.testing.assert_allclose(w_mean, w_true, atol=0.02)  # the modes, not a blend
    assert np.all(sd[:FIRST_ALPHA] < 0.06)  # one naming: every w_j is as tight as its cloud
    assert summary["naming_certainty"] == pytest.approx(SHARE, abs=1e-9)
    [final] = [r for r in fetch(env, "posteriors.json") if r["iteration"] == 1]
    assert [final[f"mean_{n}"] for n in names] == pytest.approx(mean.tolist())
    assert [final[f"sd_{n}"] for n in names] == pytest.approx(sd.tolist())
    assert final["naming_certainty"] == pytest.approx(SHARE, abs=1e-9)
    rows = fetch(env, "subqueries.json")
    assert len(rows) == 2
    for row in rows:
        assert [row[f"after_{n}"] for n in names] == pytest.approx(mean.tolist())
        assert row["after_naming_certainty"] == pytest.approx(SHARE, abs=1e-9)
        assert 0 < row["before_naming_certainty"] <= 1  # the prior, itself renamed


def test_the_psychds_package_carries_and_describes_the_naming_certainty(stored) -> None:  # noqa: ANN001
    env = stored["env"]
    url = f"/api/v1/admin/studies/{SLUG}/export/psychds.zip"
    response = env.client().get(url, headers=ADMIN)
    assert response.status_code == 200, response.text
    zf = zipfile.ZipFile(io.BytesIO(response.content))
    name = psychds.data_file_name(SLUG, "summary")
    [row] = list(csv.DictReader(io.StringIO(zf.read(name).decode("utf-8"))))
    assert float(row["naming_certainty"]) == pytest.approx(SHARE, abs=1e-9)
    [summary] = fetch(env, "summary.json")
    assert float(row["mean_w1[speed]"]) == pytest.approx(summary["mean_w1[speed]"])
    codebook = zf.read("codebook.md").decode("utf-8")
    for column in ("naming_certainty", "before_naming_certainty", "after_naming_certainty"):
        line = next(x for x in codebook.splitlines() if x.startswith(f"| `{column}` |"))
        assert "naming" in line and "undocumented" not in line
    described = psychds.describe("mean_w1[speed]", list(FEATURE_NAMES))
    assert described is not None and "reported naming" in described[0]


def test_the_posterior_api_keeps_the_samples_and_reports_the_aligned_mean(stored) -> None:  # noqa: ANN001
    env, spec = stored["env"], stored["spec"]
    url = f"/api/v1/admin/participants/{stored['id']}/posterior"
    data = env.client().get(url, params={"iteration": 1}, headers=ADMIN).json()
    np.testing.assert_array_equal(np.asarray(data["samples"]), stored["samples"])  # as stored
    np.testing.assert_array_equal(np.asarray(data["weights"]), stored["weights"])
    np.testing.assert_allclose(
        w_of(spec, data["mean"]), w_of(spec, stored["truth"]), atol=0.02
    )  # fmt: skip
    assert data["naming_certainty"] == pytest.approx(SHARE, abs=1e-9)
    assert len(data["sd"]) == spec.n_params


def test_the_participant_page_shows_the_aligned_means_and_the_certainty(stored) -> None:  # noqa: ANN001
    env, spec = stored["env"], stored["spec"]
    admin = logged_in(env)
    detail = admin.get(f"/admin/participants/{stored['id']}.json").json()
    assert detail["iteration"] == 1
    last = detail["posterior_means"][-1]
    w_true = w_of(spec, stored["truth"])
    np.testing.assert_allclose(last["w1"], w_true[0], atol=0.02)
    np.testing.assert_allclose(last["w2"], w_true[1], atol=0.02)
    certainty = {c["iteration"]: c["certainty"] for c in detail["naming_certainty"]}
    assert certainty[1] == pytest.approx(SHARE, abs=1e-9) and set(certainty) == {0, 1}
    # the marginal boxes are of the aligned samples too: w1's medians near the truth's w1
    medians = [cell["median"] for cell in detail["marginals"]["w1"]]
    np.testing.assert_allclose(medians, w_true[0], atol=0.05)
    page = admin.get(f"/admin/participants/{stored['id']}")
    assert page.status_code == 200
    assert f"Naming certainty <strong>{SHARE:.2f}</strong>" in page.text
    assert 'data-test="naming-chart"' in page.text


def test_the_analysis_takes_the_aligned_modes(stored) -> None:  # noqa: ANN001
    env, spec = stored["env"], stored["spec"]
    data = logged_in(env).get(f"/admin/studies/{SLUG}/analysis.json").json()
    w_true = w_of(spec, stored["truth"])
    points = data["reward_weights"]["points"]
    np.testing.assert_allclose(np.array(points["ŵ1"])[:, 0], w_true[0], atol=0.02)
    np.testing.assert_allclose(np.array(points["ŵ2"])[:, 0], w_true[1], atol=0.02)
    [row] = data["naming_certainty"]
    assert row["id"] == stored["id"] and row["value"] == pytest.approx(SHARE, abs=1e-9)
    assert data["median_naming_certainty"] == pytest.approx(SHARE, abs=1e-9)
    [group] = data["by_condition"]
    assert group["median_naming_certainty"] == pytest.approx(SHARE, abs=1e-9)


def test_a_rating_item_is_planned_with_the_aligned_modes(stored) -> None:  # noqa: ANN001
    env, spec = stored["env"], stored["spec"]
    with Session(env.engine) as session:
        participant = session.get_one(ParticipantRow, stored["id"])
        config = participant_config(participant)
        final = learning.snapshot_row(session=session, participant_id=stored["id"], iteration=1)
        work = learning.RatingWork(stored["id"], participant.seed, config, 0, final, [0, 1])
    w_hat = post.mean_reward_weights(spec, final)
    w_true = w_of(spec, stored["truth"])
    np.testing.assert_allclose(w_hat, w_true, atol=0.02)
    item = steps.plan_rating_item(work, LearningRuntime())
    by_variant = {v["variant"]: np.array(v["w"]) for v in item.variants.values()}
    scaled = unit_scale(w_hat)
    np.testing.assert_allclose(by_variant["w1"], scaled[0])
    np.testing.assert_allclose(by_variant["w2"], scaled[1])
    blend = unit_scale(w_of(spec, stored["plain"]))
    assert np.linalg.norm(by_variant["w1"] - blend[0]) > 0.1  # not the blend of the modes


def test_a_posterior_in_one_naming_reports_what_it_did_before(make_env) -> None:  # noqa: ANN001
    """One naming: the plain weighted mean and sd (as before issue 29), certainty 1."""
    one = finished_with(make_env, both=False)
    env, spec, names = one["env"], one["spec"], one["names"]
    samples, weights, plain = one["samples"], one["weights"], one["plain"]
    sd = np.sqrt(weights @ (samples - plain) ** 2)
    [summary] = fetch(env, "summary.json")
    assert [summary[f"mean_{n}"] for n in names] == pytest.approx(plain.tolist(), abs=1e-12)
    assert [summary[f"sd_{n}"] for n in names] == pytest.approx(sd.tolist(), abs=1e-12)
    assert summary["naming_certainty"] == 1.0
    with Session(env.engine) as session:
        final = learning.snapshot_row(session=session, participant_id=one["id"], iteration=1)
    np.testing.assert_allclose(post.mean_reward_weights(spec, final), w_of(spec, plain), atol=0)
    assert snapshots.named(final, spec).certainty == 1.0
