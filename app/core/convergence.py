"""Sampler convergence diagnostics: split-R̂, effective sample size and importance-weight ESS,
reported by every sampler with its samples (:class:`Diagnostics`).

Formulas follow Gelman et al., Bayesian Data Analysis (3rd ed.), section 11.4-11.5.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from app.core.model import Array


@dataclass
class Diagnostics:
    """What every sampler reports with its samples.

    ``rhat`` is the largest split-R̂ over parameters (across chains for MCMC, across
    independent particle populations for SMC); ``ess`` the smallest effective sample size
    over parameters (autocorrelation-based for MCMC, the importance-weight ESS for SMC).
    """

    sampler: str
    acceptance: float
    ess: float
    rhat: float
    steps: int
    seconds: float
    extra: dict

    def as_dict(self) -> dict:
        """Flat dictionary for CSV rows and JSON."""
        out = asdict(self)
        extra = out.pop("extra")
        out.update({f"{self.sampler}_{k}": v for k, v in extra.items()})
        return out


def rhat(chains: Array) -> Array:
    """Potential scale reduction per parameter for draws (chains, draws, P) (BDA3 eq. 11.4).

    Chains are treated as given (no splitting); see :func:`split_rhat`.
    """
    m, n = chains.shape[:2]
    if m < 2 or n < 2:
        return np.full(chains.shape[2], np.nan)
    means = chains.mean(axis=1)
    B = n * means.var(axis=0, ddof=1)
    W = chains.var(axis=1, ddof=1).mean(axis=0)
    var_plus = (n - 1) / n * W + B / n
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.sqrt(var_plus / W)
    return np.where(W > 0, r, np.where(B > 0, np.inf, 1.0))


def split_rhat(chains: Array) -> Array:
    """Split-R̂ per parameter: each chain's first and second halves count as separate chains."""
    n = chains.shape[1] // 2
    halves = np.concatenate([chains[:, :n], chains[:, n : 2 * n]], axis=0)
    return rhat(halves)


def effective_sample_size(chains: Array) -> Array:
    """ESS per parameter for draws (chains, draws, P), with Geyer's initial positive sequence."""
    m, n, P = chains.shape
    if n < 4:
        return np.full(P, float(m * n))
    x = chains - chains.mean(axis=1, keepdims=True)
    f = np.fft.rfft(x, n=2 * n, axis=1)
    acov = np.fft.irfft(f * np.conj(f), axis=1)[:, :n] / n  # (m, n, P)
    W = chains.var(axis=1, ddof=1).mean(axis=0)
    var_plus = (n - 1) / n * W + n * chains.mean(axis=1).var(axis=0, ddof=1) / n
    var_plus = np.where(var_plus > 0, var_plus, 1.0)
    rho = 1.0 - (W - acov.mean(axis=0)) / var_plus  # (n, P)
    ess = np.empty(P)
    for p in range(P):
        pairs = rho[: n - n % 2, p].reshape(-1, 2).sum(axis=1)
        stop = np.argmax(pairs < 0) if np.any(pairs < 0) else pairs.size
        tau = -1.0 + 2.0 * np.minimum.accumulate(pairs[:stop]).sum() if stop > 0 else 1.0
        ess[p] = m * n / max(tau, 1.0 / np.log10(max(m * n, 10)))
    return np.minimum(ess, m * n * np.log10(max(m * n, 10)))


def weight_ess(log_weights: Array) -> float:
    """Kish effective sample size of normalised importance weights."""
    lw = log_weights - np.max(log_weights)
    w = np.exp(lw)
    return float(w.sum() ** 2 / np.sum(w * w))
