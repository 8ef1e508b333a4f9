"""Convergence metric r of eq. 12: mean cosine between sampled and true parameter vectors."""

from __future__ import annotations

import numpy as np

from app.core.model import Array, ModelSpec, mode_biases, unpack


def parameter_labels(spec: ModelSpec) -> list[str]:
    """Names of the vectors r is reported for: w1..wk, alpha1..alpha{k-1}, and with the mode
    bias alpha1_b..alpha{k-1}_b (the (d + 1)-vectors (α_j, b_j))."""
    labels = [f"w{j + 1}" for j in range(spec.modes)]
    labels += [f"alpha{j + 1}" for j in range(spec.modes - 1)]
    return labels + [f"alpha{j + 1}_b" for j in range(spec.n_bias)]


def _vectors(theta: Array, spec: ModelSpec) -> Array:
    """The compared vectors (M, V, D): w_j and α_j padded to D = d + 1 with a 0, then (α_j, b_j)."""
    w, alpha = unpack(theta, spec.modes, spec.features)
    est = np.concatenate([w, alpha], axis=1)
    if not spec.mode_bias:
        return est
    b = mode_biases(theta, spec)[:, :-1, None]  # (M, k-1, 1)
    padded = np.concatenate([est, np.zeros(est.shape[:2] + (1,))], axis=2)
    return np.concatenate([padded, np.concatenate([alpha, b], axis=2)], axis=1)


def alignment(
    samples: Array, truth: Array, spec: ModelSpec, weights: Array | None = None
) -> dict[str, float]:
    """r_v = E_θ[v̂·v* / (|v̂| |v*|)] for every v ∈ {w_j, α_j} (eq. 12), and with the mode bias
    for every (α_j, b_j) too (r of α_j alone stays comparable with the bias-free model).

    samples: (M, P) flat parameters; truth: (P,); weights: (M,) or None for equal weights.
    """
    est = _vectors(np.asarray(samples, dtype=float), spec)  # (M, V, D)
    true = _vectors(np.asarray(truth, dtype=float)[None, :], spec)[0]  # (V, D)
    norms = np.linalg.norm(est, axis=-1) * np.linalg.norm(true, axis=-1)[None, :]
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.einsum("mvd,vd->mv", est, true) / norms
    cos = np.nan_to_num(cos)
    M = samples.shape[0]
    wts = np.full(M, 1.0 / M) if weights is None else np.asarray(weights) / np.sum(weights)
    return dict(zip(parameter_labels(spec), (wts @ cos).tolist(), strict=True))
