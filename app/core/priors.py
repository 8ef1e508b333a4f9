"""Priors over reward-dynamics parameters.

Both priors share the support of the paper: ||w_j|| ≤ B, ||α_j|| ≤ B (the paper bounds the
norms without giving a value) and the label-switching order β_{1,1} > β_{2,1} > ... > β_{k,1};
with β_k = 0 this is α_1[0] > α_2[0] > ... > α_{k-1}[0] > 0.

The bound B sets how sharp a user the model can represent: with B = 1 (``PAPER_BOUND``, this
project's value until issue 15, and the classes' default) and features of unit scale, no
hypothesis answers more surely than σ(|Δφ|) ≈ 0.7–0.85 or switches modes more surely than
σ(|φ|), so a consistent user's answers carry little evidence and α stays near its prior.
Ground truths with N(0, 1) entries have ‖w‖ ≈ 2.1 and ‖α‖ ≈ 3.0. ``DEFAULT_BOUND`` (5) is what
simulations and new studies use (docs/core.md, "Prior bound", has the comparison).

With the mode-utility bias (``ModelSpec.mode_bias``) each b_j is uniform on
[−bias_bound, bias_bound] (default :data:`BIAS_BOUND` = 3), independently of w and α; the label
order stays on α's first component (docs/core.md explains both choices).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from app.core import support
from app.core.model import Array, ModelSpec, pack

# |b_j| ≤ 3 lets one mode be chosen with probability up to σ(3) ≈ 0.95 where α·φ = 0 (the
# paper's H3 user, in one mode 80% of the time, needs b ≈ log 4 ≈ 1.4 or more).
BIAS_BOUND = 3.0
PAPER_BOUND = 1.0  # ||w_j||, ||α_j|| ≤ 1: the bound every run used before issue 15
DEFAULT_BOUND = 5.0  # simulations' and new studies' bound (see the module docstring)


class Prior(Protocol):
    """What a sampler needs from a prior."""

    spec: ModelSpec

    def log_prob(self, theta: Array) -> Array:
        """Unnormalised log density of flat parameters (M, P): (M,), −inf outside the support."""
        ...

    def sample(self, rng: np.random.Generator, size: int) -> Array:
        """Draw ``size`` flat parameter vectors (size, P)."""
        ...


def in_support(
    theta: Array, spec: ModelSpec, bound: float = PAPER_BOUND, bias_bound: float = BIAS_BOUND
) -> Array:
    """Boolean (M,) for theta (M, P): norms within ``bound``, the label-switching order holds,
    and (with ``spec.mode_bias``) every |b_j| ≤ ``bias_bound``."""
    k, d = spec.modes, spec.features
    theta = np.asarray(theta)
    if d <= support.MAX_FEATURES and theta.dtype == np.float64 and theta.ndim == 2:
        return support.in_support(theta, k, d, bound, spec.n_bias, bias_bound)
    # ‖w_j‖, ‖α_j‖ by np.linalg.norm (as the compiled form does for d ≤ 7), then the order
    ok = np.all(np.linalg.norm(theta[:, : (2 * k - 1) * d].reshape(-1, 2 * k - 1, d), axis=-1)
                <= bound, axis=-1)  # fmt: skip
    if k > 1:
        first = np.concatenate(
            [theta[:, k * d : (2 * k - 1) * d : d], np.zeros((theta.shape[0], 1))], axis=1
        )
        ok &= np.all(np.diff(first, axis=1) < 0, axis=1)
    if spec.mode_bias:
        b = np.asarray(theta)[:, (2 * spec.modes - 1) * spec.features :]
        ok &= np.all(np.abs(b) <= bias_bound, axis=1)
    return ok


def _check_bound(bound: float) -> None:
    if not (np.isfinite(bound) and bound > 0):
        raise ValueError(f"the prior's norm bound must be a positive number, got {bound!r}")


def uniform_ball(rng: np.random.Generator, shape: tuple[int, ...], d: int, radius: float) -> Array:
    """Uniform draws from the d-ball of ``radius``: array of ``shape + (d,)``."""
    x = rng.standard_normal(shape + (d,))
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    return x * radius * rng.random(shape + (1,)) ** (1.0 / d)


class BoundedUniformPrior:
    """The paper's prior: uniform over the support described in the module docstring."""

    def __init__(
        self, spec: ModelSpec, bound: float = PAPER_BOUND, bias_bound: float = BIAS_BOUND
    ) -> None:
        _check_bound(bound)
        self.spec = spec
        self.bound = bound
        self.bias_bound = bias_bound

    def log_prob(self, theta: Array) -> Array:
        """0 inside the support, −inf outside."""
        return np.where(in_support(theta, self.spec, self.bound, self.bias_bound), 0.0, -np.inf)

    def sample(self, rng: np.random.Generator, size: int) -> Array:
        """Exact uniform draws: flip α's first components positive, then sort them descending.

        The ball is symmetric in each coordinate, and sorting i.i.d. draws gives the uniform law
        on the ordered region, so no rejection is needed. Mode biases (if any) are drawn last,
        so without them the draws are those of the bias-free model.
        """
        k, d = self.spec.modes, self.spec.features
        w = uniform_ball(rng, (size, k), d, self.bound)
        alpha = uniform_ball(rng, (size, k - 1), d, self.bound)
        if k > 1:
            alpha[:, :, 0] = np.abs(alpha[:, :, 0])
            order = np.argsort(-alpha[:, :, 0], axis=1)
            alpha = np.take_along_axis(alpha, order[:, :, None], axis=1)
        if not self.spec.mode_bias:
            return pack(w, alpha)
        bias = rng.uniform(-self.bias_bound, self.bias_bound, size=(size, k - 1))
        return pack(w, alpha, bias)


class GaussianPrior:
    """An informative prior: a Gaussian (e.g. fitted to earlier participants' posterior samples)
    restricted to the paper's support. This is the user study's "jump-start" prior.
    """

    def __init__(
        self,
        spec: ModelSpec,
        mean: Array,
        cov: Array,
        bound: float = PAPER_BOUND,
        bias_bound: float = BIAS_BOUND,
    ) -> None:
        _check_bound(bound)
        P = spec.n_params
        mean, cov = np.asarray(mean, dtype=float), np.asarray(cov, dtype=float)
        if mean.shape != (P,) or cov.shape != (P, P):
            raise ValueError(f"mean must have shape ({P},) and cov ({P}, {P})")
        self.spec, self.mean, self.cov, self.bound = spec, mean, cov, bound
        self.bias_bound = bias_bound
        self._chol = np.linalg.cholesky(cov)

    @classmethod
    def from_samples(
        cls,
        spec: ModelSpec,
        samples: Array,
        inflate: float = 1.0,
        jitter: float = 1e-4,
        bound: float = PAPER_BOUND,
    ) -> GaussianPrior:
        """Fit mean and covariance to samples (M, P); ``inflate`` scales the covariance."""
        samples = np.asarray(samples, dtype=float)
        cov = np.cov(samples, rowvar=False) * inflate + jitter * np.eye(samples.shape[1])
        return cls(spec, samples.mean(axis=0), cov, bound=bound)

    def log_prob(self, theta: Array) -> Array:
        """Gaussian log density (unnormalised) inside the support, −inf outside."""
        z = np.linalg.solve(self._chol, (theta - self.mean).T)
        lp = -0.5 * np.sum(z * z, axis=0)
        return np.where(in_support(theta, self.spec, self.bound, self.bias_bound), lp, -np.inf)

    def sample(self, rng: np.random.Generator, size: int) -> Array:
        """Rejection-sample the truncated Gaussian; fails loudly if the support is too unlikely."""
        out: list[Array] = []
        have, tries = 0, 0
        while have < size:
            draw = self.mean + rng.standard_normal((4 * size, self.mean.size)) @ self._chol.T
            keep = draw[in_support(draw, self.spec, self.bound, self.bias_bound)]
            out.append(keep)
            have += keep.shape[0]
            tries += 1
            if tries > 200:
                raise RuntimeError("Gaussian prior puts almost no mass on the support")
        return np.concatenate(out)[:size]
