"""Posterior samplers for reward dynamics (eq. 5).

Two samplers share one interface, ``update(data) -> Posterior``:

* :class:`MetropolisHastings` — the paper's sampler: many random-walk chains run in lock-step
  from prior draws, adaptive step size during burn-in, thinning.
* :class:`SequentialMonteCarlo` — resample-move SMC that carries its particles from one answer
  to the next, tempering each new query's likelihood in adaptively chosen steps and
  rejuvenating with covariance-scaled random-walk moves. It copes with the multimodal
  posterior on which plain MH does not mix.
"""

from __future__ import annotations

import functools
import inspect
import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.special import gammaln

from app.core.convergence import (
    Diagnostics,
    effective_sample_size,
    rhat,
    split_rhat,
    weight_ess,
)
from app.core.likelihood import AnswerData, log_likelihood, log_likelihood_per_query
from app.core.logsumexp import logsumexp as fast_logsumexp
from app.core.model import Array, ModelSpec
from app.core.priors import BoundedUniformPrior, GaussianPrior, Prior
from app.core.proposals import random_walk


@dataclass
class Posterior:
    """Weighted posterior samples (M, P) with normalised weights (M,) and diagnostics."""

    samples: Array
    weights: Array
    diagnostics: Diagnostics

    def mean(self) -> Array:
        """Posterior mean of the flat parameters (P,)."""
        return self.weights @ self.samples

    def resampled(self, rng: np.random.Generator, size: int | None = None) -> Array:
        """Equally weighted draws (size, P) by systematic resampling."""
        size = self.samples.shape[0] if size is None else size
        return self.samples[systematic_resample(self.weights, rng, size)]


def systematic_resample(weights: Array, rng: np.random.Generator, size: int) -> Array:
    """Indices drawn by systematic resampling of normalised ``weights``."""
    return _systematic_indices(weights, rng.random(), size)


def _systematic_indices(weights: Array, u0: float, size: int) -> Array:
    """:func:`systematic_resample` with its one uniform draw ``u0`` given."""
    cdf = np.cumsum(weights)
    cdf[-1] = 1.0
    u = (u0 + np.arange(size)) / size
    return np.minimum(np.searchsorted(cdf, u), weights.size - 1)


def log_posterior(theta: Array, prior: Prior, data: AnswerData) -> Array:
    """Unnormalised log posterior (M,); −inf outside the prior's support."""
    lp = prior.log_prob(theta)
    ok = np.isfinite(lp)
    out = np.full(theta.shape[0], -np.inf)
    if np.any(ok):
        out[ok] = lp[ok] + log_likelihood(theta[ok], data)
    return out


class MetropolisHastings:
    """Vectorised multi-chain random-walk Metropolis-Hastings, as in the paper.

    Every call to :meth:`update` starts ``chains`` chains from fresh prior draws (or, with
    ``warm_start``, from the previous call's last states), adapts each chain's step size during
    ``burn_in`` towards ``target_acceptance`` (Robbins-Monro on the log step), then keeps every
    ``thin``-th state until ``n_samples`` samples are collected.

    After sampling, the log evidence of ``data`` is estimated by defensive importance sampling
    (:func:`importance_log_evidence`, ``evidence_draws`` draws; 0 turns it off) on a
    generator spawned from ``rng``'s seed, so the chains' draws do not depend on it; it is
    reported as ``diagnostics.extra["log_evidence"]`` (and its standard error
    ``"log_evidence_se"``), as the SMC reports its own.
    """

    name = "mh"

    def __init__(
        self,
        prior: Prior,
        *,
        n_samples: int = 1000,
        chains: int = 50,
        burn_in: int = 200,
        thin: int = 7,
        step: float = 0.15,
        target_acceptance: float = 0.3,
        warm_start: bool = False,
        evidence_draws: int | None = None,
        rng: np.random.Generator,
    ) -> None:
        if n_samples % chains:
            raise ValueError("n_samples must be a multiple of chains")
        self.prior, self.rng = prior, rng
        self.n_samples, self.chains, self.burn_in, self.thin = n_samples, chains, burn_in, thin
        self.step, self.target, self.warm_start = step, target_acceptance, warm_start
        self.evidence_draws = 4 * n_samples if evidence_draws is None else int(evidence_draws)
        self._state: Array | None = None

    def update(self, data: AnswerData) -> Posterior:
        """Sample the posterior given all answered queries in ``data``."""
        t0 = time.perf_counter()
        per_chain = self.n_samples // self.chains
        x = self._initial_states()
        lp = log_posterior(x, self.prior, data)
        log_step = np.full(self.chains, np.log(self.step))
        kept = np.empty((self.chains, per_chain, x.shape[1]))
        accepted, total_steps = 0, self.burn_in + per_chain * self.thin
        for t in range(total_steps):
            prop = x + np.exp(log_step)[:, None] * self.rng.standard_normal(x.shape)
            lp_prop = log_posterior(prop, self.prior, data)
            accept = np.log(self.rng.random(self.chains)) < lp_prop - lp
            x[accept], lp[accept] = prop[accept], lp_prop[accept]
            if t < self.burn_in:
                log_step += (accept - self.target) / np.sqrt(t + 1.0)
            else:
                accepted += int(accept.sum())
                j = t - self.burn_in
                if (j + 1) % self.thin == 0:
                    kept[:, j // self.thin] = x
        self._state = x.copy()
        samples = kept.reshape(-1, x.shape[1])
        log_z, log_z_se = None, None
        if self.evidence_draws > 0:
            is_rng = np.random.default_rng(self.rng.bit_generator.seed_seq.spawn(1)[0])
            log_z, log_z_se = importance_log_evidence(
                self.prior, data, samples, is_rng, self.evidence_draws
            )
        diag = Diagnostics(
            sampler=self.name,
            acceptance=accepted / (self.chains * per_chain * self.thin),
            ess=float(np.min(effective_sample_size(kept))),
            rhat=float(np.max(split_rhat(kept))),
            steps=total_steps,
            seconds=time.perf_counter() - t0,
            extra={
                "step_median": float(np.median(np.exp(log_step))),
                "log_evidence": log_z,
                "log_evidence_se": log_z_se,
            },
        )
        weights = np.full(samples.shape[0], 1.0 / samples.shape[0])
        return Posterior(samples, weights, diag)

    def _initial_states(self) -> Array:
        if self.warm_start and self._state is not None:
            return self._state.copy()
        return self.prior.sample(self.rng, self.chains)


def log_prior_normaliser(
    prior: Prior, rng: np.random.Generator, draws: int = 20_000
) -> float | None:
    """log ∫ exp(prior.log_prob(θ)) dθ, so that ``log_prob − this`` is a normalised density
    (None for a prior of another kind: its evidence is then unknown).

    Exact for :class:`BoundedUniformPrior` (the volume of its support: k balls for w, k − 1 for
    α with the label order keeping 1 / (2^(k−1) (k−1)!) of them, the biases' box); for a
    :class:`GaussianPrior` the Gaussian's normaliser plus the log share of its mass inside the
    support, estimated from ``draws`` draws of ``rng``.
    """
    spec = prior.spec
    k, d = spec.modes, spec.features
    if isinstance(prior, BoundedUniformPrior):
        log_ball = 0.5 * d * math.log(math.pi) + d * math.log(prior.bound) - gammaln(d / 2 + 1)
        order = (k - 1) * math.log(2.0) + gammaln(k)
        box = spec.n_bias * math.log(2.0 * prior.bias_bound)
        return float((2 * k - 1) * log_ball - order + box)
    if isinstance(prior, GaussianPrior):
        P = prior.mean.size
        log_det = 2.0 * np.sum(np.log(np.diag(prior._chol)))
        z = prior.mean + rng.standard_normal((draws, P)) @ prior._chol.T
        inside = np.mean(np.isfinite(prior.log_prob(z)))
        return float(0.5 * P * math.log(2 * math.pi) + 0.5 * log_det + math.log(inside))
    return None


def importance_log_evidence(
    prior: Prior,
    data: AnswerData,
    samples: Array,
    rng: np.random.Generator,
    draws: int,
    *,
    prior_share: float = 0.3,
    dof: float = 4.0,
) -> tuple[float | None, float | None]:
    """Defensive importance-sampling estimate of log p(D) and its standard error (nats);
    (None, None) for a prior without a known normaliser (:func:`log_prior_normaliser`).

    The proposal q = ``prior_share``·prior + (1 − ``prior_share``)·t, a multivariate t (``dof``
    degrees of freedom) with the mean and 1.5 × the covariance of the posterior ``samples``
    (M, P); draws are taken from both components in those shares and weighted by the mixture
    (the balance heuristic), p(D) ≈ mean prior(θ)·p(D | θ) / q(θ). The prior share bounds
    every weight by p(D | θ) / ``prior_share``, so the estimate stays finite where the t
    misses part of the posterior.
    """
    log_norm = log_prior_normaliser(prior, rng)
    if log_norm is None:
        return None, None
    samples = np.asarray(samples, dtype=float)
    P = samples.shape[1]
    n_prior = max(1, int(round(prior_share * draws)))
    n_t = draws - n_prior
    mean = samples.mean(axis=0)
    cov = 1.5 * np.cov(samples, rowvar=False) + 1e-9 * np.eye(P)
    chol = np.linalg.cholesky(cov)
    z = rng.standard_normal((n_t, P))
    u = rng.chisquare(dof, size=(n_t, 1)) / dof
    theta = np.concatenate([prior.sample(rng, n_prior), mean + (z @ chol.T) / np.sqrt(u)])
    log_prior = prior.log_prob(theta) - log_norm
    y = np.linalg.solve(chol, (theta - mean).T)
    maha = np.sum(y * y, axis=0)
    log_t = (
        gammaln((dof + P) / 2)
        - gammaln(dof / 2)
        - 0.5 * P * math.log(dof * math.pi)
        - np.sum(np.log(np.diag(chol)))
        - 0.5 * (dof + P) * np.log1p(maha / dof)
    )
    log_q = np.logaddexp(math.log(prior_share) + log_prior, math.log1p(-prior_share) + log_t)
    ok = np.isfinite(log_prior)
    log_w = np.full(draws, -np.inf)
    log_w[ok] = log_prior[ok] + log_likelihood(theta[ok], data) - log_q[ok]
    log_z = float(fast_logsumexp(log_w) - math.log(draws))
    w = np.exp(log_w - log_w.max())
    return log_z, float(w.std() / w.mean() / math.sqrt(draws))


class SequentialMonteCarlo:
    """Resample-move SMC over the growing data set, with adaptive likelihood tempering.

    The ``n_particles`` particles form ``populations`` independent populations (resampled and
    moved separately), so R̂ across populations is an honest check of agreement. Each new
    query's likelihood enters through temperatures 0 < λ_1 < ... < 1 chosen so that every
    population's weight ESS stays above ``ess_threshold``·size; after each such step the
    population is resampled and moved by random-walk MH with its own covariance (scaled
    adaptively), for as many steps as needed for ~90% of particles to have moved. With
    ``mode_jumps`` each move stage ends with one MH step proposing a mode jump (w_i ↔ w_j,
    see :func:`jump_kinds`), which a random walk cannot make once the modes are apart.

    Every tempering stage also updates each population's estimate of the log marginal
    likelihood (the evidence) of the data absorbed (:attr:`log_evidence`); resampling and
    moves leave it unchanged, so it is bookkeeping only and changes no particle or draw.
    """

    name = "smc"

    def __init__(
        self,
        prior: Prior,
        *,
        n_particles: int = 1000,
        populations: int = 4,
        ess_threshold: float = 0.5,
        min_moves: int = 2,
        max_moves: int = 20,
        mode_jumps: bool = False,
        rng: np.random.Generator,
    ) -> None:
        self._configure(prior, n_particles, populations, ess_threshold, min_moves, max_moves,
                        mode_jumps, rng)  # fmt: skip
        self.particles = prior.sample(rng, n_particles)
        self.log_w = np.zeros(n_particles)
        self.loglik = np.zeros(n_particles)  # log-likelihood of the data absorbed so far
        self.scale = 2.38 / np.sqrt(self.particles.shape[1])
        self.seen = 0
        self.log_z: Array | None = np.zeros(populations)  # per population; None: unknown

    def _configure(
        self,
        prior: Prior,
        n_particles: int,
        populations: int,
        ess_threshold: float,
        min_moves: int,
        max_moves: int,
        mode_jumps: bool,
        rng: np.random.Generator,
    ) -> None:
        """Check and set the options (everything but the particles and their state)."""
        if n_particles % populations:
            raise ValueError("n_particles must be a multiple of populations")
        if not 0.0 < ess_threshold <= 1.0:
            raise ValueError("ess_threshold is a fraction of the population size, in (0, 1]")
        self.prior, self.rng = prior, rng
        self.M, self.pops, self.threshold = n_particles, populations, ess_threshold
        self.min_moves, self.max_moves = min_moves, max_moves
        self.mode_jumps = bool(mode_jumps) and prior.spec.modes > 1
        self._stats = {"accepted": 0, "proposed": 0, "moves": 0, "stages": 0, "jumps": 0}

    def get_state(self) -> dict:
        """Everything needed to continue this sampler later (arrays, floats and the RNG state).

        Together with :meth:`from_state` this lets a server keep a participant's sampler in a
        database between answers; the continuation is bit-identical to an uninterrupted run.
        """
        return {
            "particles": self.particles.copy(),
            "log_w": self.log_w.copy(),
            "loglik": self.loglik.copy(),
            "scale": float(self.scale),
            "seen": int(self.seen),
            "rng": self.rng.bit_generator.state,
            "log_z": None if self.log_z is None else self.log_z.copy(),
        }

    @classmethod
    def from_state(cls, prior: Prior, state: dict, **options: object) -> SequentialMonteCarlo:
        """Rebuild a sampler saved by :meth:`get_state` (same ``options`` as when it was made).

        A state without ``log_z`` (saved before the evidence was tracked) still loads; its
        evidence is then unknown (:attr:`log_evidence` None) from there on.
        """
        rng = np.random.default_rng()
        rng.bit_generator.state = state["rng"]
        smc = cls.__new__(cls)  # no prior draw: every array comes from the state
        smc._configure(prior, len(state["particles"]), rng=rng, **{**_options(cls), **options})
        smc.particles = np.array(state["particles"], dtype=float)
        smc.log_w = np.array(state["log_w"], dtype=float)
        smc.loglik = np.array(state["loglik"], dtype=float)
        smc.scale, smc.seen = float(state["scale"]), int(state["seen"])
        smc.log_z = _stored_log_z(state.get("log_z"), smc.pops)
        return smc

    @property
    def log_evidence(self) -> float | None:
        """Estimated log marginal likelihood log p(D) of the data absorbed (None: unknown).

        Each population is an independent SMC whose product of mean incremental weights is an
        unbiased estimate Z_p of p(D); the estimate is log mean_p Z_p.
        """
        if self.log_z is None:
            return None
        return float(fast_logsumexp(self.log_z) - np.log(self.pops))

    @property
    def population_log_evidence(self) -> Array | None:
        """Every population's own estimate log Z_p (populations,), or None when unknown."""
        return None if self.log_z is None else self.log_z.copy()

    def update(self, data: AnswerData) -> Posterior:
        """Absorb the queries of ``data`` not yet seen (data must extend the previous data)."""
        t0 = time.perf_counter()
        self._stats = dict.fromkeys(self._stats, 0)
        if len(data) < self.seen:
            raise ValueError("SMC data can only grow; start a new sampler for other data")
        for q in range(self.seen, len(data)):
            self._absorb(data.subset(slice(0, q)), data.subset(slice(q, q + 1)))
            self.seen = q + 1
        return self.posterior(time.perf_counter() - t0)

    def rejuvenate(self, data: AnswerData) -> Posterior:
        """Resample every population and move it on the full posterior of ``data`` (all seen)."""
        t0 = time.perf_counter()
        if len(data) != self.seen or self.seen == 0:
            raise ValueError("rejuvenate needs the data the sampler has absorbed (at least one)")
        self._stats = dict.fromkeys(self._stats, 0)
        last = data.subset(slice(len(data) - 1, len(data)))
        ll_last = log_likelihood(self.particles, last)
        self.loglik -= ll_last
        ll_last = ll_last[self._resample()]
        self.loglik += self._move(data, 1.0, ll_last)
        return self.posterior(time.perf_counter() - t0)

    def jump(self, data: AnswerData) -> int:
        """One mode-jump MH step of every particle on the full posterior of ``data`` (all of
        it absorbed; see :func:`mode_jump`), whether or not ``mode_jumps`` is on; returns the
        number of particles that jumped."""
        if len(data) != self.seen or self.seen == 0:
            raise ValueError("jump needs the data the sampler has absorbed (at least one)")
        before = self._stats["jumps"]
        last = data.subset(slice(len(data) - 1, len(data)))
        ll_last = log_likelihood(self.particles, last)
        self.loglik -= ll_last
        ll_last = self._jump(data, 1.0, ll_last, self.prior.log_prob(self.particles))
        self.loglik += ll_last
        return self._stats["jumps"] - before

    def posterior(self, seconds: float = 0.0) -> Posterior:
        """The current particles, weights and diagnostics."""
        w = np.exp(self.log_w - self.log_w.max())
        w /= w.sum()
        st = self._stats
        diag = Diagnostics(
            sampler=self.name,
            acceptance=st["accepted"] / st["proposed"] if st["proposed"] else float("nan"),
            ess=weight_ess(self.log_w),
            rhat=self._population_rhat(w),
            steps=st["moves"],
            seconds=seconds,
            extra={
                "stages": st["stages"],
                "unique": unique_rows(self.particles),
                "scale": float(self.scale),
                "jumps": st["jumps"],
                "log_evidence": self.log_evidence,
            },
        )
        return Posterior(self.particles.copy(), w, diag)

    def _absorb(self, old: AnswerData, new: AnswerData) -> None:
        ll_new = log_likelihood(self.particles, new)
        lam = 0.0
        while lam < 1.0:
            nxt = self._next_temperature(ll_new, lam)
            increment = (nxt - lam) * ll_new
            self._add_evidence(increment)
            self.log_w += increment
            lam = nxt
            self._stats["stages"] += 1
            if lam < 1.0 or self._min_population_ess() < self.threshold * self.M / self.pops:
                ll_new = ll_new[self._resample()]
                ll_new = self._move(_concat(old, new), lam, ll_new)
        self.loglik += ll_new

    def _add_evidence(self, increment: Array) -> None:
        """log Z_p += log Σ w·exp(increment) − log Σ w for every population p (before the
        weights take the increment): the mean incremental weight of this tempering stage."""
        if self.log_z is None:
            return
        lw = self.log_w.reshape(self.pops, -1)
        inc = increment.reshape(self.pops, -1)
        self.log_z = self.log_z + fast_logsumexp(lw + inc, axis=1) - fast_logsumexp(lw, axis=1)

    def _next_temperature(self, ll_new: Array, lam: float) -> float:
        """Largest λ' ≤ 1 keeping every population's ESS ≥ threshold (bisection)."""
        target = self.threshold * self.M / self.pops

        def min_ess(nxt: float) -> float:
            return _min_ess((self.log_w + (nxt - lam) * ll_new).reshape(self.pops, -1))

        if min_ess(1.0) >= target:
            return 1.0
        lo, hi = lam, 1.0
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if min_ess(mid) >= target else (lo, mid)
        return max(lo, lam + 1e-6)

    def _min_population_ess(self) -> float:
        return _min_ess(self.log_w.reshape(self.pops, -1))

    def _resample(self) -> Array:
        """Resample each population in place; returns the indices used."""
        size = self.M // self.pops
        idx = []
        for p in range(self.pops):
            lw = self.log_w[p * size : (p + 1) * size]
            w = np.exp(lw - lw.max())
            idx.append(p * size + systematic_resample(w / w.sum(), self.rng, size))
        idx = np.concatenate(idx)
        self.particles, self.loglik = self.particles[idx], self.loglik[idx]
        self.log_w = np.zeros(self.M)
        return idx

    def _move(self, data: AnswerData, lam: float, ll_new: Array) -> Array:
        """Random-walk MH moves of the tempered posterior; returns the moved ll_new."""
        size, P = self.M // self.pops, self.particles.shape[1]
        cov = np.empty((self.pops, P, P))
        for p in range(self.pops):
            cov[p] = np.cov(self.particles[p * size : (p + 1) * size], rowvar=False)
        chol = np.linalg.cholesky(cov + 1e-6 * np.eye(P))
        log_prior = self.prior.log_prob(self.particles)
        not_moved = np.ones(self.M, dtype=bool)
        steps, acc_total = 0, 0
        while steps < self.max_moves:
            z = self.rng.standard_normal((self.pops, size, P))
            prop = random_walk(self.particles, chol, z, self.scale)
            accept, ll_new = self._metropolis(prop, data, lam, ll_new, log_prior)
            not_moved &= ~accept
            steps += 1
            accepted = int(np.count_nonzero(accept))
            acc_total += accepted
            self._adapt_scale(accepted / self.M)  # accept.mean(), the same number
            if steps >= self.min_moves and np.count_nonzero(not_moved) / self.M < 0.1:
                break
        self._stats["accepted"] += acc_total
        self._stats["proposed"] += steps * self.M
        self._stats["moves"] += steps
        if self.mode_jumps:
            ll_new = self._jump(data, lam, ll_new, log_prior)
        return ll_new

    def _jump(self, data: AnswerData, lam: float, ll_new: Array, log_prior: Array) -> Array:
        """One mode-jump MH step for every particle (see :func:`mode_jump`); returns ll_new.

        The proposal is a deterministic, volume-preserving involution drawn independently of
        the particle, so the acceptance ratio is the tempered posterior ratio alone and the
        step leaves the tempered posterior invariant.
        """
        spec = self.prior.spec
        kind = self.rng.integers(len(jump_kinds(spec)), size=self.M)
        prop = mode_jump(self.particles, spec, kind)
        accept, ll_new = self._metropolis(prop, data, lam, ll_new, log_prior)
        self._stats["jumps"] += int(accept.sum())
        return ll_new

    def _metropolis(
        self, prop: Array, data: AnswerData, lam: float, ll_new: Array, log_prior: Array
    ) -> tuple[Array, Array]:
        """Accept or reject ``prop`` for every particle under the tempered posterior (prior ×
        earlier answers × the newest answer's likelihood to the power ``lam``), updating the
        particles, ``log_prior`` and the log-likelihoods in place; returns (accepted, ll_new).
        The proposals must be symmetric (a random walk) or involutions, so the ratio is the
        posterior's alone."""
        lp_prop = self.prior.log_prob(prop)
        ok = np.isfinite(lp_prop)
        ll_old_p = np.full(self.M, -np.inf)
        ll_new_p = np.full(self.M, -np.inf)
        if np.any(ok):
            per_query = log_likelihood_per_query(prop[ok], data)
            ll_old_p[ok] = per_query[:-1].sum(axis=0)
            ll_new_p[ok] = per_query[-1]
        cur = log_prior + self.loglik + lam * ll_new
        new_lp = lp_prop + ll_old_p + lam * ll_new_p
        accept = np.log(self.rng.random(self.M)) < new_lp - cur
        np.copyto(self.particles, prop, where=accept[:, None])
        np.copyto(log_prior, lp_prop, where=accept)
        np.copyto(self.loglik, ll_old_p, where=accept)
        return accept, np.where(accept, ll_new_p, ll_new)

    def _adapt_scale(self, rate: float) -> None:
        # Keep the random-walk acceptance in a useful band (about 0.2-0.4).
        self.scale *= float(np.exp(0.5 * (rate - 0.3)))
        self.scale = min(max(self.scale, 0.02), 3.0)  # np.clip's value

    def _population_rhat(self, weights: Array) -> float:
        size = self.M // self.pops
        draws = np.empty((self.pops, size, self.particles.shape[1]))
        for p in range(self.pops):
            w = weights[p * size : (p + 1) * size]
            idx = _systematic_indices(w / w.sum(), _rhat_uniform(p), size)
            draws[p] = self.particles[p * size : (p + 1) * size][idx]
        return float(np.max(rhat(draws)))


@functools.cache
def _options(cls: type) -> dict:
    """The options of ``cls.__init__`` and their defaults (all but the prior, the particle
    count and the generator), for :meth:`SequentialMonteCarlo.from_state`."""
    return {
        name: p.default
        for name, p in inspect.signature(cls.__init__).parameters.items()
        if name not in ("self", "prior", "n_particles", "rng")
    }


_RHAT_UNIFORMS: dict[int, float] = {}


def _rhat_uniform(p: int) -> float:
    """The first uniform of ``np.random.default_rng(p)``: population p's draw in the R̂."""
    if p not in _RHAT_UNIFORMS:
        _RHAT_UNIFORMS[p] = float(np.random.default_rng(p).random())
    return _RHAT_UNIFORMS[p]


def _min_ess(log_weights: Array) -> float:
    """The smallest row's :func:`~app.core.convergence.weight_ess` of (rows, n) log weights,
    the same numbers row by row, in one pass."""
    w = np.exp(log_weights - np.max(log_weights, axis=1, keepdims=True))
    return float(np.min(w.sum(axis=1) ** 2 / np.sum(w * w, axis=1)))


def unique_rows(x: Array) -> int:
    """The number of distinct rows of a float array (M, P): ``np.unique(x, axis=0)``'s count.

    Rows sorted by their first column: when every run of equal first entries holds one row
    (copies of it), the count is the runs'; otherwise (or with non-finite entries) it is
    ``np.unique``'s own.
    """
    if x.shape[0] < 2:
        return int(x.shape[0])
    if x.shape[1] == 0 or not np.all(np.isfinite(x)):
        return int(np.unique(x, axis=0).shape[0])
    rows = x[np.argsort(x[:, 0])]
    same_first = rows[1:, 0] == rows[:-1, 0]
    same_row = np.all(rows[1:] == rows[:-1], axis=1)
    if np.array_equal(same_first, same_row):
        return int(1 + np.count_nonzero(~same_first))
    return int(np.unique(x, axis=0).shape[0])


def jump_kinds(spec: ModelSpec) -> list[tuple[int, int, bool]]:
    """The mode-jump involutions of :func:`mode_jump` for ``spec``: (i, j, reflect).

    For every pair of modes i < j: swap w_i and w_j (``reflect`` False). For k = 2 also the
    label swap reflected through the label order (``reflect`` True): w_1 ↔ w_2 with α's
    components after the first and the bias negated. Relabelling the modes leaves the
    likelihood unchanged but breaks the order α_1[0] > 0, so this is the relabelled twin of
    flipping the sign of α_1[0] alone: it reaches the other side of the order constraint, which
    a random walk crosses only through α_1[0] ≈ 0.
    """
    k = spec.modes
    kinds = [(i, j, False) for i in range(k) for j in range(i + 1, k)]
    if k == 2:
        kinds.append((0, 1, True))
    return kinds


def mode_jump(theta: Array, spec: ModelSpec, kind: Array) -> Array:
    """Apply the involution ``jump_kinds(spec)[kind[m]]`` to every particle θ_m (M, P).

    Each is linear with determinant ±1 and its own inverse, so an MH step proposing it
    (chosen independently of θ) accepts with the posterior ratio alone.
    """
    k, d = spec.modes, spec.features
    out = np.array(theta, dtype=float, copy=True)
    kind = np.broadcast_to(np.asarray(kind), (out.shape[0],))
    for n, (i, j, reflect) in enumerate(jump_kinds(spec)):
        rows = kind == n
        if not np.any(rows):
            continue
        sub = out[rows]
        wi, wj = sub[:, i * d : (i + 1) * d].copy(), sub[:, j * d : (j + 1) * d].copy()
        sub[:, i * d : (i + 1) * d], sub[:, j * d : (j + 1) * d] = wj, wi
        if reflect:  # k = 2: α = [α0, α_rest] → [α0, −α_rest], b → −b
            sub[:, k * d + 1 : (2 * k - 1) * d] *= -1.0
            sub[:, (2 * k - 1) * d :] *= -1.0
        out[rows] = sub
    return out


def _stored_log_z(value: object, populations: int) -> Array | None:
    """The per-population log evidence of a stored state (None when it was not stored)."""
    if value is None:
        return None
    log_z = np.array(value, dtype=float).reshape(-1)
    if log_z.shape != (populations,):
        raise ValueError(f"stored log_z has {log_z.size} entries for {populations} populations")
    return log_z


def _concat(old: AnswerData, new: AnswerData) -> AnswerData:
    out = AnswerData(old.spec)
    out.parent = np.concatenate([old.parent, new.parent])
    out.delta = np.concatenate([old.delta, new.delta])
    out.answers = np.concatenate([old.answers, new.answers])
    out.weak = np.concatenate([old.weak, new.weak])
    return out
