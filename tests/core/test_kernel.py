"""The fused float32 kernel against the exact float64 forward recursion (eq. 6), any k, s, G."""

import numpy as np
import pytest

from app.core.acquisition import QuerySelector
from app.core.kernel import FusedKernel, exact_scores
from app.core.model import ModelSpec, transition_prior
from app.core.parallel import ParallelKernel
from app.core.priors import BoundedUniformPrior

RTOL, ATOL = 2e-4, 2e-6  # as for the k = 2 kernel in test_acquisition.py


def make_G(kind: str, k: int, rng: np.random.Generator) -> np.ndarray:
    if kind == "random":
        return rng.dirichlet(np.ones(k), size=k)
    return transition_prior(kind, k)


def problem(k: int, s: int, G: str, seed: int, N: int = 60, M: int = 80, bias: bool = False):
    rng = np.random.default_rng(seed)
    spec = ModelSpec.create(k, 4, s, make_G(G, k, rng), mode_bias=bias)
    feats = rng.uniform(-1, 1, size=(N, spec.n_nodes, spec.features))
    theta = BoundedUniformPrior(spec).sample(rng, M)
    weights = rng.dirichlet(np.ones(M))
    return spec, feats, theta, weights


def assert_best_is_optimal(fast: np.ndarray, exact: np.ndarray, method: str) -> None:
    best = np.argmin(exact) if method == "volume" else np.argmax(exact)
    chosen = np.argmin(fast) if method == "volume" else np.argmax(fast)
    assert abs(exact[chosen] - exact[best]) <= 1e-5 * max(1.0, abs(exact[best]))


@pytest.mark.parametrize("G", ["uniform", "identity", "band", "random"])
@pytest.mark.parametrize("s", [1, 2, 3])
@pytest.mark.parametrize("k", [1, 2, 3, 4])
def test_fused_kernel_agrees_with_exact_path(k, s, G):
    spec, feats, theta, weights = problem(k, s, G, seed=100 * k + 10 * s + len(G))
    kernel = FusedKernel(feats, spec)
    expected = "pair" if k == 2 and G in ("uniform", "band") else "forward"  # band: uniform
    assert kernel.path == expected
    for method in ("volume", "information"):
        exact = exact_scores(feats, theta, weights, spec, method)
        for chunk in (None, 7):  # the default, and partial last chunks
            fast = kernel.scores(theta, weights, method, chunk=chunk)
            np.testing.assert_allclose(fast, exact, rtol=RTOL, atol=ATOL)
        assert_best_is_optimal(fast, exact, method)


@pytest.mark.parametrize("k, G", [(2, "random"), (3, "band"), (4, "uniform")])
def test_rows_and_threads_give_the_same_scores(k, G):
    spec, feats, theta, weights = problem(k, 2, G, seed=k, N=301)
    kernel = FusedKernel(feats, spec)
    whole = kernel.scores(theta, weights, "information")
    rows = np.random.default_rng(0).permutation(301)[:45]
    np.testing.assert_allclose(
        kernel.scores(theta, weights, "information", rows=rows), whole[rows], rtol=1e-6
    )
    threaded = kernel.scores(theta, weights, "information", chunk=16, threads=2)
    np.testing.assert_allclose(threaded, whole, rtol=1e-6)


def test_parallel_kernel_equals_one_process_for_the_general_model():
    spec, feats, theta, weights = problem(3, 2, "band", seed=5, N=1001, M=200)
    one = FusedKernel(feats, spec)
    rows = np.random.default_rng(1).permutation(1001)[:97]
    with ParallelKernel(feats, spec, workers=2) as two:
        for method in ("volume", "information"):
            np.testing.assert_array_equal(
                two.scores(theta, weights, method), one.scores(theta, weights, method)
            )
            np.testing.assert_allclose(
                two.scores(theta, weights, method, rows=rows),
                one.scores(theta, weights, method)[rows],
                rtol=1e-6,
            )


@pytest.mark.parametrize("method", ["volume", "information"])
@pytest.mark.parametrize(
    "k, G", [(1, "uniform"), (2, "band"), (3, "band"), (3, "uniform"), (5, "random")]
)
def test_selector_uses_the_fused_kernel_and_picks_the_exact_best(k, G, method):
    spec, feats, theta, weights = problem(k, 2, G, seed=7 * k, N=400, M=120)
    selector = QuerySelector(feats, spec, method)
    assert isinstance(selector.kernel, FusedKernel)
    exact = selector.scores(theta, weights, exact=True)
    choice = selector.select(theta, weights, rng=np.random.default_rng(0))
    assert_best_is_optimal(choice.scores, exact, method)
    np.testing.assert_allclose(choice.scores, exact, rtol=RTOL, atol=ATOL)


def test_large_parameters_stay_exact():
    """σ's exponent clipped where it could overflow float32; transition exponents past the
    bound send the call to the exact path."""
    spec, feats, theta, weights = problem(3, 2, "band", seed=3)
    kernel = FusedKernel(feats, spec)
    d = spec.features
    big_w = theta.copy()
    big_w[:, : 3 * d] *= 60.0  # |w·Δφ| up to ~ 400
    big_a = theta.copy()
    big_a[:, 3 * d :] *= 60.0  # |α·φ| past 80
    for th in (big_w, big_a):
        for method in ("volume", "information"):
            fast = kernel.scores(th, weights, method)
            exact = exact_scores(feats, th, weights, spec, method)
            assert np.all(np.isfinite(fast))
            np.testing.assert_allclose(fast, exact, rtol=1e-3, atol=1e-5)


def test_rows_equal_G_with_a_zero_entry_uses_the_forward_path():
    rng = np.random.default_rng(2)
    spec = ModelSpec.create(2, 3, 2, np.array([[1.0, 0.0], [1.0, 0.0]]), initial=[0.5, 0.5])
    feats = rng.uniform(-1, 1, size=(50, 7, 3))
    theta = BoundedUniformPrior(spec).sample(rng, 60)
    weights = np.full(60, 1 / 60)
    kernel = FusedKernel(feats, spec)
    assert kernel.path == "forward"
    exact = exact_scores(feats, theta, weights, spec, "information")
    np.testing.assert_allclose(kernel.scores(theta, weights, "information"), exact, RTOL, ATOL)


@pytest.mark.parametrize("k, G", [(2, "uniform"), (3, "band")])
def test_features_of_large_norm_neither_overflow_nor_lose_accuracy(k, G):
    """The driving database has features of norm up to 67: the exponents must be clipped so
    that nothing overflows (the pair path's denominator multiplies three of them)."""
    spec, feats, theta, weights = problem(k, 2, G, seed=11)
    feats = feats * 30.0  # norms up to 60
    kernel = FusedKernel(feats, spec)
    for method in ("volume", "information"):
        with np.errstate(over="raise", invalid="raise"):
            fast = kernel.scores(theta, weights, method)
        exact = exact_scores(feats, theta, weights, spec, method)
        np.testing.assert_allclose(fast, exact, rtol=RTOL, atol=ATOL)


@pytest.mark.parametrize("G", ["uniform", "identity", "band", "random"])
@pytest.mark.parametrize("s", [1, 2, 3])
@pytest.mark.parametrize("k", [2, 3])
def test_fused_kernel_with_mode_bias_agrees_with_exact_path(k, s, G):
    """u_j = exp(α_j·φ + b_j): the pair and the forward paths add the bias per sample."""
    spec, feats, theta, weights = problem(k, s, G, seed=7 + 100 * k + 10 * s + len(G), bias=True)
    assert np.abs(theta[:, -(k - 1) :]).max() > 1.4  # biases as large as H3 needs are drawn
    kernel = FusedKernel(feats, spec)
    assert kernel.path == ("pair" if k == 2 and G in ("uniform", "band") else "forward")
    for method in ("volume", "information"):
        exact = exact_scores(feats, theta, weights, spec, method)
        for chunk in (None, 7):
            fast = kernel.scores(theta, weights, method, chunk=chunk)
            np.testing.assert_allclose(fast, exact, rtol=RTOL, atol=ATOL)
        assert_best_is_optimal(fast, exact, method)
    if G != "identity":  # the bias changes the scores (under G = I the modes never move)
        plain = ModelSpec.create(k, 4, s, spec.G, spec.initial)
        other = FusedKernel(feats, plain).scores(theta[:, : plain.n_params], weights, "volume")
        assert not np.allclose(kernel.scores(theta, weights, "volume"), other, rtol=1e-3)


def test_mode_bias_through_workers_selector_and_the_exact_fallback():
    spec, feats, theta, weights = problem(3, 2, "band", seed=9, N=301, M=90, bias=True)
    one = FusedKernel(feats, spec)
    with ParallelKernel(feats, spec, workers=2) as two:
        np.testing.assert_array_equal(
            two.scores(theta, weights, "information"), one.scores(theta, weights, "information")
        )
    selector = QuerySelector(feats, spec, "information")
    exact = selector.scores(theta, weights, exact=True)
    choice = selector.select(theta, weights, rng=np.random.default_rng(0))
    assert_best_is_optimal(choice.scores, exact, "information")
    for k, G in ((3, "band"), (2, "uniform")):
        spec_k, feats_k, th, wt = problem(k, 2, G, seed=4, bias=True)
        th[:, -(k - 1) :] *= 40.0  # |b| past 80: the exact path (forward) or clipping (pair)
        fast = FusedKernel(feats_k, spec_k).scores(th, wt, "volume")
        assert np.all(np.isfinite(fast))
        exact_k = exact_scores(feats_k, th, wt, spec_k, "volume")
        np.testing.assert_allclose(fast, exact_k, rtol=1e-3, atol=1e-5)


@pytest.mark.parametrize("k, G", [(3, "band"), (2, "identity-ish")])
def test_queries_past_the_transition_bound_alone_take_the_exact_path(k, G):
    """A wide prior (‖α_j‖ up to 5) on a database with a few parent nodes of large ‖φ‖ (as the
    driving database has): the forward path cannot take those queries in float32, so they
    alone are scored exactly and every score still equals the exact one."""
    from app.core.priors import BoundedUniformPrior

    rng = np.random.default_rng(12)
    if G == "band":
        spec = ModelSpec.create(k, 3, 2, transition_prior("band", k))
    else:
        spec = ModelSpec.create(k, 3, 2, np.array([[0.8, 0.2], [0.3, 0.7]]))
    feats = rng.uniform(-1, 1, size=(120, 7, 3))
    feats[[5, 17, 90], 0] *= 30.0  # q0 of three queries: ‖φ‖ ≈ 30, 30 · 5 > 80
    theta = BoundedUniformPrior(spec, bound=5.0).sample(rng, 80)
    weights = rng.random(80)
    weights /= weights.sum()
    kernel = FusedKernel(feats, spec)
    assert kernel.path == "forward" and kernel._params(theta, weights) is None
    for method in ("information", "volume"):
        exact = exact_scores(feats, theta, weights, spec, method)
        fast = kernel.scores(theta, weights, method)
        np.testing.assert_allclose(fast, exact, rtol=RTOL, atol=ATOL)
        rows = np.array([90, 3, 17, 44])
        np.testing.assert_allclose(kernel.scores(theta, weights, method, rows=rows), fast[rows])


def test_compiled_exp_and_log_are_float32_accurate():
    """The pair path's own exp and log (app.core.pair_kernel) agree with float64 to a few
    float32 ulps over the range they are used on, and clip outside it."""
    from app.core.pair_kernel import EXP_LIMIT, _exp, _log

    ulp = float(np.finfo(np.float32).eps)
    for x in np.linspace(-87.0, float(EXP_LIMIT), 2001).astype(np.float32):
        got = float(_exp(x))
        assert abs(got - np.exp(np.float64(x))) <= 2 * ulp * np.exp(np.float64(x))
    assert float(_exp(np.float32(300.0))) == float(_exp(EXP_LIMIT))
    for y in np.geomspace(1e-30, 1.0, 2001).astype(np.float32):
        exact = np.log(np.float64(y))
        assert abs(float(_log(y)) - exact) <= 2 * ulp * max(1.0, abs(exact))
    assert float(_log(np.float32(0.0))) == float(_log(np.float32(1e-30)))


@pytest.mark.parametrize("d", [1, 4, 5, 9])
@pytest.mark.parametrize("s", [1, 3])
def test_pair_path_agrees_with_exact_path_for_any_number_of_features(d, s):
    """The compiled pair path takes features four at a time: d = 1, 5, 9 leave remainders."""
    rng = np.random.default_rng(40 + d + s)
    spec = ModelSpec.create(2, d, s)
    feats = rng.uniform(-1, 1, size=(70, spec.n_nodes, d))
    theta = BoundedUniformPrior(spec).sample(rng, 90)
    weights = rng.dirichlet(np.ones(90))
    kernel = FusedKernel(feats, spec)
    assert kernel.path == "pair"
    for method in ("volume", "information"):
        exact = exact_scores(feats, theta, weights, spec, method)
        np.testing.assert_allclose(kernel.scores(theta, weights, method), exact, RTOL, ATOL)


@pytest.mark.parametrize("bias, lapse", [(False, 0.0), (True, 0.1)])
def test_pair_path_scores_do_not_depend_on_blocks_rows_or_threads(bias, lapse):
    """A query's pair-path score is the same bits whichever block, rows or thread it is in."""
    spec, feats, theta, weights = problem(2, 2, "uniform", seed=9, N=523, M=77, bias=bias)
    spec = spec.with_answer_model(lapse)
    kernel = FusedKernel(feats, spec)
    assert kernel.path == "pair"
    rows = np.random.default_rng(3).permutation(523)[:61]
    for method in ("volume", "information"):
        whole = kernel.scores(theta, weights, method)
        np.testing.assert_allclose(whole, exact_scores(feats, theta, weights, spec, method),
                                   RTOL, ATOL)  # fmt: skip
        for chunk in (1, 7, 100):
            np.testing.assert_array_equal(kernel.scores(theta, weights, method, chunk), whole)
        np.testing.assert_array_equal(kernel.scores(theta, weights, method, rows=rows), whole[rows])
        np.testing.assert_array_equal(
            kernel.scores(theta, weights, method, chunk=50, threads=3), whole
        )


def test_pair_path_with_large_parameters_stays_finite_and_exact():
    """|w·Δφ| and |α·φ| far past float32's exp range: the pair path clips its exponents at
    80/3 and still matches the exact path."""
    spec, feats, theta, weights = problem(2, 2, "uniform", seed=4)
    kernel = FusedKernel(feats, spec)
    for scale in (slice(0, 2 * spec.features), slice(2 * spec.features, None)):
        big = theta.copy()
        big[:, scale] *= 60.0
        for method in ("volume", "information"):
            fast = kernel.scores(big, weights, method)
            assert np.all(np.isfinite(fast))
            exact = exact_scores(feats, big, weights, spec, method)
            np.testing.assert_allclose(fast, exact, rtol=1e-3, atol=1e-5)


def test_the_warm_up_compiles_the_pair_path_for_the_types_the_kernel_passes():
    """After ``pair_kernel.warm_up`` (which ``scripts/warm_numba.py`` calls before tests) no
    pair-path call compiles another signature: no selection pays numba's compile."""
    from app.core.pair_kernel import pair_scores, warm_up

    warm_up()
    before = list(pair_scores.signatures)
    for bias, lapse in ((False, 0.0), (True, 0.05)):
        spec, feats, theta, weights = problem(2, 2, "uniform", seed=1, N=90, M=33, bias=bias)
        kernel = FusedKernel(feats, spec.with_answer_model(lapse))
        for method in ("volume", "information"):
            kernel.scores(theta, weights, method)
            kernel.scores(theta, weights, method, rows=np.array([4, 2, 80]))
            kernel.scores(theta, weights, method, chunk=10, threads=2)
    assert list(pair_scores.signatures) == before and len(before) >= 1
