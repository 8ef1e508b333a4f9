"""Convergence metric r of eq. 12: mean cosine between sampled and true parameter vectors."""

from __future__ import annotations

import numpy as np

from app.core.model import Array, ModelSpec, unpack


def parameter_labels(spec: ModelSpec) -> list[str]:
    """Names of the vectors r is reported for: w1..wk, alpha1..alpha{k-1}."""
    return [f"w{j + 1}" for j in range(spec.modes)] + [
        f"alpha{j + 1}" for j in range(spec.modes - 1)
    ]


def alignment(
    samples: Array, truth: Array, spec: ModelSpec, weights: Array | None = None
) -> dict[str, float]:
    """r_v = E_θ[v̂·v* / (|v̂| |v*|)] for every v ∈ {w_j, α_j} (eq. 12).

    samples: (M, P) flat parameters; truth: (P,); weights: (M,) or None for equal weights.
    """
    w_s, a_s = unpack(samples, spec.modes, spec.features)
    w_t, a_t = unpack(np.asarray(truth, dtype=float)[None, :], spec.modes, spec.features)
    est = np.concatenate([w_s, a_s], axis=1)  # (M, 2k-1, d)
    true = np.concatenate([w_t, a_t], axis=1)[0]  # (2k-1, d)
    norms = np.linalg.norm(est, axis=-1) * np.linalg.norm(true, axis=-1)[None, :]
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.einsum("mvd,vd->mv", est, true) / norms
    cos = np.nan_to_num(cos)
    M = samples.shape[0]
    wts = np.full(M, 1.0 / M) if weights is None else np.asarray(weights) / np.sum(weights)
    return dict(zip(parameter_labels(spec), (wts @ cos).tolist(), strict=True))
