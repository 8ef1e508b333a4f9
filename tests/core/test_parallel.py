"""ParallelKernel (app.core.parallel) on real worker processes: uneven shards, row subsets in
any order, bad input, the per-worker setup hook, and the scoring helpers of app.core.kernel."""

from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np
import pytest

from app.core.kernel import FusedKernel, exact_scores, scores_from_probabilities
from app.core.model import ModelSpec, answer_probabilities
from app.core.parallel import ParallelKernel, exit_with_parent
from app.core.priors import BoundedUniformPrior

N = 101  # not a multiple of the worker count: shards of unequal size


def _mark(folder: str) -> None:
    """Worker setup: leave a file named after the worker's process id (picklable)."""
    Path(folder, f"worker-{os.getpid()}").write_text("ready")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    rng = np.random.default_rng(21)
    spec = ModelSpec.create(2, 3, 2)
    feats = rng.uniform(-1, 1, size=(N, spec.n_nodes, spec.features))
    theta = BoundedUniformPrior(spec).sample(rng, 64)
    weights = rng.dirichlet(np.ones(64))
    marks = tmp_path_factory.mktemp("workers")
    kernel = ParallelKernel(feats, spec, workers=3, setup=functools.partial(_mark, str(marks)))
    try:
        yield spec, feats, theta, weights, kernel, marks
    finally:
        kernel.close()


def test_shards_cover_the_database_without_overlap(world):
    *_, kernel, _ = world
    assert kernel.workers == 3
    assert kernel.bounds[0][0] == 0 and kernel.bounds[-1][1] == N
    for (_, hi), (lo, _) in zip(kernel.bounds[:-1], kernel.bounds[1:], strict=True):
        assert hi == lo
    sizes = [hi - lo for lo, hi in kernel.bounds]
    assert max(sizes) - min(sizes) <= 1


@pytest.mark.parametrize("method", ["volume", "information"])
def test_whole_database_scores_equal_one_process_and_the_exact_path(world, method):
    spec, feats, theta, weights, kernel, _ = world
    got = kernel.scores(theta, weights, method)
    np.testing.assert_array_equal(got, FusedKernel(feats, spec).scores(theta, weights, method))
    np.testing.assert_allclose(
        got, exact_scores(feats, theta, weights, spec, method), rtol=2e-4, atol=2e-6
    )


def test_rows_in_any_order_with_repeats_across_shards(world):
    spec, feats, theta, weights, kernel, _ = world
    whole = kernel.scores(theta, weights, "information")
    rows = np.array([100, 0, 50, 50, 33, 34, 67, 1, 100])
    got = kernel.scores(theta, weights, "information", rows=rows)
    assert got.shape == (rows.size,)
    np.testing.assert_allclose(got, whole[rows], rtol=1e-6)
    # All rows of one shard only.
    lo, hi = kernel.bounds[1]
    np.testing.assert_allclose(
        kernel.scores(theta, weights, "volume", rows=np.arange(lo, hi)),
        kernel.scores(theta, weights, "volume")[lo:hi],
        rtol=1e-6,
    )


def test_empty_rows_give_no_scores(world):
    _, _, theta, weights, kernel, _ = world
    out = kernel.scores(theta, weights, "volume", rows=np.array([], dtype=int))
    assert out.shape == (0,)


@pytest.mark.parametrize("rows", [[-1], [0, N], [N + 5]])
def test_rows_outside_the_database_are_refused(world, rows):
    _, _, theta, weights, kernel, _ = world
    with pytest.raises(IndexError, match=rf"rows must be query indices in \[0, {N}\)"):
        kernel.scores(theta, weights, "volume", rows=np.array(rows))


def test_an_unknown_method_raises_through_the_workers(world):
    _, _, theta, weights, kernel, _ = world
    with pytest.raises(ValueError, match="unknown scored method 'entropy'"):
        kernel.scores(theta, weights, "entropy")
    # The pool still works afterwards.
    assert kernel.scores(theta, weights, "volume").shape == (N,)


def test_every_worker_ran_the_setup_hook(world):
    *_, kernel, marks = world
    kernel.scores(world[2], world[3], "volume")
    names = sorted(p.name for p in Path(marks).iterdir())
    assert 1 <= len(names) <= kernel.workers
    assert all(n.startswith("worker-") and n != f"worker-{os.getpid()}" for n in names)


def test_exit_with_parent_does_nothing_in_the_main_process():
    import threading

    before = {t.name for t in threading.enumerate()}
    exit_with_parent()
    assert "exit-with-parent" not in {t.name for t in threading.enumerate()} - before


def test_context_manager_closes_the_pool():
    spec = ModelSpec.create(1, 2, 1)
    feats = np.random.default_rng(0).normal(size=(10, 3, 2))
    theta = np.array([[0.5, -0.5], [0.1, 0.2]])
    with ParallelKernel(feats, spec, workers=1) as kernel:
        out = kernel.scores(theta, np.array([0.5, 0.5]), "volume")
    assert out.shape == (10,)
    with pytest.raises(RuntimeError):
        kernel.scores(theta, np.array([0.5, 0.5]), "volume")


# --- Scores from probabilities -------------------------------------------------------------


def test_scores_from_probabilities_known_values():
    # One query, two samples, two answers.
    P = np.array([[[1.0, 0.0], [0.0, 1.0]]])
    w = np.array([0.5, 0.5])
    # Mean answer law (1/2, 1/2): volume Σ mean² = 1/2; information = log 2 − 0.
    assert scores_from_probabilities(P, w, "volume")[0] == pytest.approx(0.5)
    assert scores_from_probabilities(P, w, "information")[0] == pytest.approx(np.log(2))
    # Samples that agree carry no information.
    same = np.array([[[0.3, 0.7], [0.3, 0.7]]])
    assert scores_from_probabilities(same, w, "information")[0] == pytest.approx(0.0, abs=1e-12)
    assert scores_from_probabilities(same, w, "volume")[0] == pytest.approx(0.09 + 0.49)
    with pytest.raises(ValueError, match="unknown scored method 'max'"):
        scores_from_probabilities(P, w, "max")


def test_fused_kernel_refuses_an_unknown_method_and_exact_scores_match_the_definition():
    rng = np.random.default_rng(2)
    spec = ModelSpec.create(2, 2, 2)
    feats = rng.normal(size=(12, 7, 2))
    theta = BoundedUniformPrior(spec).sample(rng, 10)
    weights = np.full(10, 0.1)
    with pytest.raises(ValueError, match="unknown scored method 'best'"):
        FusedKernel(feats, spec).scores(theta, weights, "best")
    P = answer_probabilities(feats, theta, spec)
    for method in ("volume", "information"):
        np.testing.assert_allclose(
            exact_scores(feats, theta, weights, spec, method),
            scores_from_probabilities(P, weights, method),
            rtol=1e-10,
        )


GS = {
    "rows equal, k=2": np.array([[0.3, 0.7], [0.3, 0.7]]),
    "rows equal, k=3": np.tile([0.2, 0.5, 0.3], (3, 1)),
    "rows equal with a zero": np.tile([0.4, 0.0, 0.6], (3, 1)),
    "absorbing last mode": np.array([[0.5, 0.3, 0.2], [0.1, 0.6, 0.3], [0.0, 0.0, 1.0]]),
    "absorbing first mode": np.array([[1.0, 0.0, 0.0], [0.2, 0.5, 0.3], [0.3, 0.3, 0.4]]),
}


@pytest.mark.parametrize("G", list(GS), ids=list(GS))
@pytest.mark.parametrize("bias", [False, True])
def test_fused_kernel_agrees_with_the_exact_path_for_unusual_transition_priors(G, bias):
    matrix = GS[G]
    k = matrix.shape[0]
    initial = np.full(k, 1.0 / k)  # a given law: absorbing chains have degenerate π
    spec = ModelSpec.create(k, 3, 2, matrix, initial=initial, mode_bias=bias)
    rng = np.random.default_rng(k + 10 * bias)
    feats = rng.uniform(-1, 1, size=(40, spec.n_nodes, 3))
    theta = BoundedUniformPrior(spec).sample(rng, 50)
    weights = rng.dirichlet(np.ones(50))
    kernel = FusedKernel(feats, spec)
    for method in ("volume", "information"):
        np.testing.assert_allclose(
            kernel.scores(theta, weights, method),
            exact_scores(feats, theta, weights, spec, method),
            rtol=2e-4,
            atol=2e-6,
        )
