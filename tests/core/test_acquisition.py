"""Acquisition functions: known rankings, eq. 11 vs the expected-removal form, fast vs exact."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.core.acquisition import (
    FusedKernel,
    QuerySelector,
    Screening,
    exact_scores,
    scores_from_probabilities,
)
from app.core.likelihood import AnswerData
from app.core.model import ModelSpec, answer_probabilities, transition_prior
from app.core.priors import BoundedUniformPrior
from app.core.samplers import SequentialMonteCarlo
from app.core.users import SimulatedUser, draw_ground_truth

SPEC = ModelSpec.create(2, 3, 2)


def posterior_like(rng, M=400):
    """Samples that agree that feature 1 is good (w[1] = 0.8 in both modes) and disagree on
    the sign of feature 0, as after some learning."""
    theta = BoundedUniformPrior(SPEC).sample(rng, M) * 0.3
    theta[:, 0] = 0.5 * np.sign(rng.normal(size=M))
    theta[:, 3] = 0.5 * np.sign(rng.normal(size=M))
    theta[:, 1] = theta[:, 4] = 0.8
    return theta


def hand_built_database():
    """Query 0: the options differ in feature 1, whose answer every sample already knows.
    Query 1: the options differ in feature 0, on which the samples disagree."""
    db = np.zeros((2, 7, 3))
    db[0, [1, 3, 5], 1] = 3.0
    db[1, [1, 3, 5], 0] = 3.0
    return db


@pytest.mark.parametrize("method", ["volume", "information"])
@pytest.mark.parametrize("exact", [True, False])
def test_informative_query_ranks_first(method, exact):
    rng = np.random.default_rng(0)
    theta = posterior_like(rng)
    sel = QuerySelector(hand_built_database(), SPEC, method)
    scores = sel.scores(theta, exact=exact)
    order = np.argsort(scores) if method == "volume" else np.argsort(-scores)
    assert list(order) == [1, 0]
    assert sel.select(theta, rng=rng).index == 1


def test_volume_removal_prefers_identical_options_information_gain_does_not():
    """The flaw Bıyık et al. (2019) describe: options that do not differ make every sample
    predict 50/50, which minimises eq. 11 although the answer teaches nothing."""
    rng = np.random.default_rng(1)
    theta = posterior_like(rng)
    db = np.concatenate([np.zeros((1, 7, 3)), hand_built_database()])  # query 0: identical
    vr = QuerySelector(db, SPEC, "volume").scores(theta, exact=True)
    ig = QuerySelector(db, SPEC, "information").scores(theta, exact=True)
    assert np.argmin(vr) == 0 and vr[0] == pytest.approx(0.25)
    assert np.argmax(ig) == 2 and ig[0] == pytest.approx(0.0, abs=1e-12)


def test_identical_options_carry_no_information():
    rng = np.random.default_rng(1)
    theta = posterior_like(rng)
    db = np.concatenate([np.zeros((1, 7, 3)), hand_built_database()])
    ig = QuerySelector(db, SPEC, "information").scores(theta, exact=True)
    assert ig[0] == pytest.approx(0.0, abs=1e-12)
    assert np.all(ig >= -1e-12)


def test_eq11_equals_expected_volume_removal():
    """Σ_a (Σ_m P)² / M² = 1 − E_a[E_θ[1 − P(a | θ)]] with p(a | D) = mean_m P (Section V)."""
    rng = np.random.default_rng(2)
    feats = rng.uniform(-1, 1, size=(20, 7, 3))
    theta = posterior_like(rng, 300)
    P = answer_probabilities(feats, theta, SPEC)
    M = theta.shape[0]
    eq11 = np.sum(P.sum(axis=1) ** 2, axis=1) / M**2
    expected_removed = np.zeros(20)
    for n in range(20):
        for a in range(4):
            p_a = P[n, :, a].mean()
            expected_removed[n] += p_a * np.mean(1.0 - P[n, :, a])
    np.testing.assert_allclose(1.0 - eq11, expected_removed, rtol=1e-12)
    score = scores_from_probabilities(P, np.full(M, 1 / M), "volume")
    np.testing.assert_allclose(score, eq11, rtol=1e-12)
    assert np.argmin(score) == np.argmax(expected_removed)


@pytest.mark.parametrize("method", ["volume", "information"])
@pytest.mark.parametrize("s", [1, 2, 3])
def test_fused_float32_kernel_agrees_with_exact_path(method, s):
    rng = np.random.default_rng(s)
    spec = ModelSpec.create(2, 5, s, np.array([[0.7, 0.3], [0.7, 0.3]]))
    feats = rng.uniform(-1, 1, size=(500, spec.n_nodes, 5))
    theta = BoundedUniformPrior(spec).sample(rng, 700)
    weights = rng.dirichlet(np.ones(700))
    exact = exact_scores(feats, theta, weights, spec, method)
    for threads in (1, 2):
        fast = FusedKernel(feats, spec).scores(theta, weights, method, chunk=37, threads=threads)
        np.testing.assert_allclose(fast, exact, rtol=2e-4, atol=2e-6)
    best = np.argmin(exact) if method == "volume" else np.argmax(exact)
    chosen = np.argmin(fast) if method == "volume" else np.argmax(fast)
    assert abs(exact[chosen] - exact[best]) <= 1e-5 * max(1.0, abs(exact[best]))


def test_exact_path_for_general_G_and_chunk_independence():
    rng = np.random.default_rng(4)
    spec = ModelSpec.create(3, 2, 2, transition_prior("band", 3))
    feats = rng.normal(size=(50, 7, 2))
    theta = BoundedUniformPrior(spec).sample(rng, 60)
    w = np.full(60, 1 / 60)
    a = exact_scores(feats, theta, w, spec, "information", chunk=7)
    b = exact_scores(feats, theta, w, spec, "information", chunk=50)
    np.testing.assert_allclose(a, b, rtol=1e-12)
    kernel = QuerySelector(feats, spec, "information").kernel  # the fused kernel's forward path
    assert isinstance(kernel, FusedKernel) and kernel.path == "forward"
    np.testing.assert_allclose(kernel.scores(theta, w, "information"), a, rtol=2e-4, atol=2e-6)


@pytest.mark.parametrize("method", ["volume", "information", "random"])
def test_asked_queries_are_excluded(method):
    rng = np.random.default_rng(5)
    feats = rng.uniform(-1, 1, size=(30, 7, 3))
    theta = posterior_like(rng, 100)
    sel = QuerySelector(feats, SPEC, method)
    asked: list[int] = []
    for _ in range(30):
        asked.append(sel.select(theta, exclude=asked, rng=rng).index)
    assert sorted(asked) == list(range(30))
    with pytest.raises(ValueError, match="every query"):
        sel.select(theta, exclude=asked, rng=rng)


def test_selector_refuses_bad_input():
    with pytest.raises(ValueError, match="acquisition must be one of"):
        QuerySelector(np.zeros((3, 7, 3)), SPEC, "entropy")
    with pytest.raises(ValueError, match="features must be"):
        QuerySelector(np.zeros((3, 5, 3)), SPEC, "volume")


def test_large_database_is_scored_in_bounded_chunks():
    """N = 100 000 with M = 50: the fused kernel never holds more than one chunk of work."""
    rng = np.random.default_rng(6)
    spec = ModelSpec.create(2, 5, 2)
    feats = rng.uniform(-1, 1, size=(100_000, 7, 5)).astype(np.float32)
    theta = BoundedUniformPrior(spec).sample(rng, 50)
    scores = QuerySelector(feats, spec, "volume").scores(theta)
    assert scores.shape == (100_000,) and np.all(np.isfinite(scores))
    np.testing.assert_allclose(
        scores[:200], exact_scores(feats[:200], theta, np.full(50, 0.02), spec, "volume"), rtol=2e-4
    )


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), k=st.integers(1, 3), scale=st.floats(0.1, 5.0))
def test_information_gain_is_non_negative_and_zero_for_identical_options(seed, k, scale):
    rng = np.random.default_rng(seed)
    spec = ModelSpec.create(k, 3, 2, rng.dirichlet(np.ones(k), size=k))
    feats = scale * rng.normal(size=(6, 7, 3))
    feats[0, 2] = feats[0, 1]  # every sub-query of query 0 has identical options
    feats[0, 4], feats[0, 6] = feats[0, 3], feats[0, 5]
    theta = scale * rng.normal(size=(40, spec.n_params))
    P = answer_probabilities(feats, theta, spec)
    ig = scores_from_probabilities(P, np.full(40, 1 / 40), "information")
    assert np.all(ig >= -1e-10)
    assert ig[0] == pytest.approx(0.0, abs=1e-10)


def test_parallel_kernel_gives_the_same_scores_as_one_process():
    rng = np.random.default_rng(7)
    spec = ModelSpec.create(2, 5, 2)
    feats = rng.uniform(-1, 1, size=(1001, 7, 5))
    theta = BoundedUniformPrior(spec).sample(rng, 300)
    one = QuerySelector(feats, spec, "information")
    two = QuerySelector(feats, spec, "information", workers=2)
    try:
        np.testing.assert_array_equal(two.scores(theta), one.scores(theta))
        asked = [int(np.argmax(one.scores(theta)))]
        assert two.select(theta, exclude=asked, rng=rng).index != asked[0]
    finally:
        two.close()


def learned_posteriors(feats, spec, rng, n: int, answers: int = 12):
    """Posteriors (samples, weights) of an SMC after 0, 3, 6, ... answers of an oracle user."""
    user = SimulatedUser(draw_ground_truth(spec, rng), spec, "oracle", rng)
    smc = SequentialMonteCarlo(BoundedUniformPrior(spec), n_particles=n, rng=rng)
    data, out = AnswerData(spec), []
    post = smc.update(data)
    for i in range(answers + 1):
        if i % 3 == 0:
            out.append((post.samples, post.weights))
        q = int(rng.integers(feats.shape[0]))
        data.append(feats[q], user.answer(feats[q]))
        post = smc.update(data)
    return out


@pytest.mark.parametrize("method", ["volume", "information"])
def test_screened_selection_rescores_candidates_on_the_whole_posterior(method):
    rng = np.random.default_rng(11)
    spec = ModelSpec.create(2, 5, 2)
    feats = rng.uniform(-1, 1, size=(700, 7, 5))
    (theta, weights), *_ = learned_posteriors(feats, spec, rng, 400, answers=3)[1:]
    full = QuerySelector(feats, spec, method)
    screened = QuerySelector(feats, spec, method, screen=Screening(particles=50, candidates=40))
    exclude = list(range(0, 700, 7))
    choice = screened.select(theta, weights, exclude=exclude, rng=rng)
    rescored = np.flatnonzero(np.isfinite(choice.scores))
    assert choice.screened == rescored.size == 40
    assert not set(rescored) & set(exclude) and choice.index in rescored
    reference = full.scores(theta, weights)  # the candidates carry their full-posterior score
    np.testing.assert_allclose(choice.scores[rescored], reference[rescored], rtol=1e-5)
    best = np.nanargmin if method == "volume" else np.nanargmax
    assert choice.index == rescored[best(choice.scores[rescored])]
    assert choice.score == choice.scores[choice.index]


@pytest.mark.parametrize("world_seed", [0, 1])
def test_screened_selection_finds_the_best_query_of_learned_posteriors(world_seed):
    """128 draws and 256 candidates out of 3000 queries: the chosen query's information gain
    on the whole posterior is (nearly always exactly) the best one's."""
    rng = np.random.default_rng(world_seed)
    spec = ModelSpec.create(2, 5, 2)
    feats = rng.uniform(-1, 1, size=(3000, 7, 5))
    full = QuerySelector(feats, spec, "information")
    screened = QuerySelector(feats, spec, "information", screen=Screening(128, 256))
    same, ratios = 0, []
    posteriors = learned_posteriors(feats, spec, rng, 1000)
    for theta, weights in posteriors:
        best = full.select(theta, weights, rng=rng)
        choice = screened.select(theta, weights, rng=rng)
        same += choice.index == best.index
        ratios.append(best.scores[choice.index] / best.score)
    assert same >= len(posteriors) - 1
    assert min(ratios) > 0.97


def test_screening_is_skipped_where_it_would_not_save_work():
    rng = np.random.default_rng(5)
    feats = rng.uniform(-1, 1, size=(300, 7, 3))
    theta = BoundedUniformPrior(SPEC).sample(rng, 100)
    full = QuerySelector(feats, SPEC, "information").select(theta, rng=rng)
    for screen in (Screening(particles=100, candidates=10), Screening(10, candidates=300)):
        choice = QuerySelector(feats, SPEC, "information", screen=screen).select(theta, rng=rng)
        assert choice.screened is None and choice.index == full.index
        np.testing.assert_array_equal(choice.scores, full.scores)
    with pytest.raises(ValueError, match="particles >= 1"):
        Screening(0, 10)


def test_screening_never_picks_an_excluded_query():
    rng = np.random.default_rng(9)
    feats = rng.uniform(-1, 1, size=(200, 7, 3))
    theta = BoundedUniformPrior(SPEC).sample(rng, 200)
    sel = QuerySelector(feats, SPEC, "information", screen=Screening(20, 5))
    asked = list(range(190))
    for _ in range(5):  # 10 left, then fewer than the 5 candidates: screening turns itself off
        asked.append(sel.select(theta, exclude=asked, rng=rng).index)
    assert len(set(asked)) == len(asked) == 195


def test_scores_of_chosen_rows_equal_the_whole_database_scores():
    rng = np.random.default_rng(3)
    spec = ModelSpec.create(2, 5, 2)
    feats = rng.uniform(-1, 1, size=(501, 7, 5))
    theta = BoundedUniformPrior(spec).sample(rng, 64)
    rows = rng.permutation(501)[:77]
    exact = QuerySelector(feats, spec, "information")
    np.testing.assert_array_equal(
        exact.scores(theta, exact=True, rows=rows), exact.scores(theta, exact=True)[rows]
    )
    np.testing.assert_allclose(exact.scores(theta, rows=rows), exact.scores(theta)[rows], 1e-5)
    two = QuerySelector(feats, spec, "information", workers=2)
    try:
        np.testing.assert_allclose(two.scores(theta, rows=rows), exact.scores(theta)[rows], 1e-5)
    finally:
        two.close()
