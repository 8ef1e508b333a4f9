"""Sampler diagnostics (split-R̂, effective sample size, importance-weight ESS) and the
diagnosis of a simulated truth that was learned badly (:func:`diagnose_truth`).

Formulas follow Gelman et al., Bayesian Data Analysis (3rd ed.), section 11.4-11.5.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass, field

import numpy as np

from app.core.kernel import FusedKernel, exact_scores
from app.core.metrics import alignment
from app.core.model import (
    Array,
    ModelSpec,
    mode_biases,
    mode_utilities,
    pack,
    sigmoid,
    transition_matrices,
    unpack,
)
from app.core.priors import PAPER_BOUND, BoundedUniformPrior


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


# --- Why a truth was learned badly -------------------------------------------------------------


@dataclass(frozen=True)
class DiagnosisThresholds:
    """Where :func:`diagnose_truth` draws its lines (docs/core.md explains each)."""

    same_modes_cos: float = 0.95  # cos(w_i*, w_j*) at or above: the true modes look alike
    min_disagreement: float = 0.05  # share of sub-queries the true modes answer differently
    min_mode_share: float = 0.05  # a true mode used less than this is never observed
    collapse_cos: float = 0.9  # mean cos(w_i, w_j) over posterior samples: collapsed
    switch_margin: float = 0.3  # relabelled truth's mean r(w) better by this: label switching
    named_r: float = 0.5  # every r up to naming at least this: learned up to naming
    weak_label_gap: float = 0.05  # k = 2: truth_label_gap below this: weak label order
    mixed_concentration: float = 0.5  # mixed labellings need every ‖E[w_j]‖ ≥ this × E‖w_j‖
    stuck_spread: float = 0.8  # posterior sd / prior sd of α (and b) at or above: at the prior


@dataclass
class TruthDiagnosis:
    """What the posterior of one simulated truth does (see :func:`diagnose_truth`)."""

    r: dict[str, float]  # r (eq. 12) as learned
    r_relabelled: dict[str, float]  # r against the truth with its modes relabelled (best one)
    # r once every sample takes one naming of its modes (align_naming), against the truth's
    # best relabelling: how well the modes were learned whatever they are called
    r_up_to_naming: dict[str, float]
    relabelling: tuple[int, ...]  # that relabelling: learned mode j ↔ true mode relabelling[j]
    truth_cos_w: float  # largest cos(w_i*, w_j*) over pairs of true modes
    truth_disagreement: float  # smallest share of database sub-queries two true modes disagree on
    truth_choice_gap: float  # smallest mean |σ(w_i*·Δφ) − σ(w_j*·Δφ)| over the database
    truth_mode_share: list[float]  # how often each true mode is in use on the database
    truth_label_gap: float  # k = 2: how much the database's transitions depend on α_1[0]'s sign
    posterior_cos_w: float  # largest mean over samples of cos(w_i, w_j)
    posterior_mean_cos_w: float  # largest cos(E[w_i], E[w_j])
    posterior_concentration: float  # smallest ‖E[w_j]‖ / E‖w_j‖ (≈ 0 near the prior)
    alpha_spread: float  # mean posterior sd / prior sd over α's (and b's) entries
    # k ≥ 2: how open the naming of the modes still is and what one query could say about it
    naming: NamingInformation | None = None
    findings: list[str] = field(default_factory=list)

    @property
    def verdict(self) -> str:
        """The first finding (``unidentifiable`` explains the others), or ``none``."""
        return self.findings[0] if self.findings else "none"


def relabel(theta: Array, spec: ModelSpec, order: tuple[int, ...]) -> Array:
    """Parameters (P,) with mode j of the result being mode ``order[j]`` of ``theta`` (P,).

    β and the mode biases are re-referenced to the new last mode (β_k = 0, b_k = 0), so the
    model's probabilities are unchanged; the label order of the prior may not hold.
    """
    return relabel_samples(np.asarray(theta, dtype=float)[None], spec, order)[0]


def relabel_samples(theta: Array, spec: ModelSpec, order: tuple[int, ...]) -> Array:
    """:func:`relabel` of every row of ``theta`` (M, P)."""
    theta = np.asarray(theta, dtype=float)
    pick = list(order)
    w, alpha = unpack(theta, spec.modes, spec.features)
    beta = mode_utilities(alpha)[:, pick]
    out_w, out_a = w[:, pick], beta[:, :-1] - beta[:, -1:]
    c = mode_biases(theta, spec)
    if c is None:
        return pack(out_w, out_a)
    c = c[:, pick]
    return pack(out_w, out_a, c[:, :-1] - c[:, -1:])


def align_naming(samples: Array, weights: Array, spec: ModelSpec, rounds: int = 20) -> Array:
    """The samples (M, P) with each one's modes renamed to agree with the others: a truth-free
    relabelling, as for label switching in mixture models.

    Each sample takes the relabelling of its modes (:func:`relabel_samples`) nearest to a
    pivot, first the highest-weight sample, then the weighted mean of the aligned samples,
    until the assignment stops changing (at most ``rounds``). Distances are Euclidean over a
    view in which renaming the modes only permutes rows: w_j, β_j − mean(β) and b_j − mean(b)
    per mode (α_j = β_j − β_k itself re-references every mode to the last one). A posterior
    holding both namings of the same modes becomes one holding one naming; every sample's
    probabilities are unchanged where G and π are the same under the renaming (rows-equal G
    and uniform π, e.g. the default).
    """
    samples = np.asarray(samples, dtype=float)
    if spec.modes == 1:
        return samples
    return naming_alignment(samples, weights, spec, rounds)[0]


def naming_alignment(
    samples: Array, weights: Array, spec: ModelSpec, rounds: int = 20
) -> tuple[Array, Array]:
    """:func:`align_naming`'s samples (M, P) and which renaming of its modes each got (M,; 0:
    none, the order of ``itertools.permutations``): samples of one group name their modes
    alike."""
    samples = np.asarray(samples, dtype=float)
    if spec.modes == 1:
        return samples, np.zeros(samples.shape[0], dtype=np.intp)
    variants, pick = _naming_pick(samples, weights, spec, rounds)
    return variants[pick, np.arange(samples.shape[0])], pick


def naming_groups(samples: Array, weights: Array, spec: ModelSpec, rounds: int = 20) -> Array:
    """(M,): which renaming of its modes :func:`align_naming` gives each sample (see
    :func:`naming_alignment`)."""
    return naming_alignment(samples, weights, spec, rounds)[1]


def mode_concentration(samples: Array, weights: Array, spec: ModelSpec) -> float:
    """The smallest ‖E[w_j]‖ / E‖w_j‖ over the modes of the samples as they are named."""
    wts = np.asarray(weights, dtype=float) / np.sum(weights)
    return _posterior_modes(np.asarray(samples, dtype=float), wts, spec)[2]


def aligned_concentration(samples: Array, weights: Array, spec: ModelSpec) -> float:
    """:func:`mode_concentration` once the samples take one naming (:func:`align_naming`): near
    1 when every mode's w is learned up to its naming, near 0 for a posterior still spread like
    the prior."""
    return mode_concentration(align_naming(samples, weights, spec), weights, spec)


def _naming_pick(
    samples: Array, weights: Array, spec: ModelSpec, rounds: int
) -> tuple[Array, Array]:
    """Every renaming of every sample (O, M, P) and the one :func:`align_naming` picks (M,)."""
    wts = np.asarray(weights, dtype=float) / np.sum(weights)
    orders = list(itertools.permutations(range(spec.modes)))
    variants = np.stack([relabel_samples(samples, spec, o) for o in orders])  # (O, M, P)
    views = np.stack([_naming_view(v, spec) for v in variants])  # (O, M, V)
    rows = np.arange(samples.shape[0])
    pivot, pick = views[0, int(np.argmax(wts))], None
    for _ in range(rounds):
        nearest = np.argmin(np.sum((views - pivot) ** 2, axis=-1), axis=0)  # (M,)
        if pick is not None and np.array_equal(nearest, pick):
            break
        pick = nearest
        pivot = wts @ views[pick, rows]
    return variants, pick


ROUNDING_NATS = 1e-12  # information below this is float64 rounding: counted as 0
FLOAT32_NATS = 1e-5  # ... float32 rounding (the fused kernel), likewise


@dataclass(frozen=True)
class NamingInformation:
    """How open the naming of the modes still is, and how much one query could settle it.

    The posterior's samples fall into groups by the renaming :func:`align_naming` gives them
    (:func:`naming_groups`): samples of one group call the same learned mode "mode 1". With
    g that group, ``entropy`` is H(g) (ln 2 ≈ 0.69 nats when the posterior holds two namings
    equally, 0 when it holds one) and ``best`` / ``median`` the largest and the median over the
    database's queries of I(answer; g) = H(Σ_g π_g p_g) − Σ_g π_g H(p_g), with p_g the
    answer distribution of group g (below the scorer's rounding, ``ROUNDING_NATS`` or
    ``FLOAT32_NATS``, counted as 0).
    """

    entropy: float  # nats
    best: float  # nats, the most informative query of the database about the naming
    median: float  # nats
    shares: list[float]  # posterior mass of each group (renaming order)

    @property
    def queries_at_best_rate(self) -> float:
        """``entropy`` / ``best``: how many queries as informative as the best one it would take
        to settle the naming (inf when no query says anything about it)."""
        if self.entropy <= 0:
            return 0.0
        return self.entropy / self.best if self.best > 0 else float("inf")


def naming_information(
    samples: Array,
    weights: Array,
    spec: ModelSpec,
    features: Array,
    *,
    max_queries: int | None = None,
    exact: bool = False,
) -> NamingInformation:
    """:class:`NamingInformation` of a posterior (samples (M, P), weights (M,)) on the database
    ``features`` (N, 2**(s+1) − 1, d), all of it or every ``N // max_queries``-th query.

    By the chain rule I(a; g) = I(a; θ) − Σ_g π_g I(a; θ | g), each term scored by the fused
    float32 kernel of the query selection (``exact``: the float64 forward recursion).
    """
    samples = np.asarray(samples, dtype=float)
    wts = np.asarray(weights, dtype=float) / np.sum(weights)
    groups = naming_groups(samples, wts, spec)
    ids = [g for g in np.unique(groups) if wts[groups == g].sum() > 0]
    pi = np.array([wts[groups == g].sum() for g in ids])
    shares = [float(wts[groups == g].sum() / pi.sum()) for g in range(math.factorial(spec.modes))]
    if len(ids) < 2:
        return NamingInformation(0.0, 0.0, 0.0, shares)
    pi = pi / pi.sum()
    entropy = float(-np.sum(pi * np.log(pi)))
    step = 1 if max_queries is None else max(1, features.shape[0] // max_queries)
    feats = np.asarray(features[::step], dtype=float)
    kernel = None if exact else FusedKernel(feats, spec)

    def information(theta: Array, w: Array) -> Array:
        if kernel is None:
            return exact_scores(feats, theta, w, spec, "information")
        return kernel.scores(theta, w, "information")

    info = information(samples, wts)
    for g, p in zip(ids, pi, strict=True):
        members = groups == g
        info -= p * information(samples[members], wts[members] / p)
    info[info < (ROUNDING_NATS if exact else FLOAT32_NATS)] = 0.0  # the groups answer alike
    return NamingInformation(entropy, float(info.max()), float(np.median(info)), shares)


def _naming_view(theta: Array, spec: ModelSpec) -> Array:
    """Per sample (M, V): every mode's w_j, β_j − mean_j β and (with the bias) b_j − mean_j b,
    mode by mode, so that renaming the modes permutes blocks and changes no distance."""
    w, alpha = unpack(theta, spec.modes, spec.features)
    beta = mode_utilities(alpha)
    parts = [w, beta - beta.mean(axis=1, keepdims=True)]
    c = mode_biases(theta, spec)
    if c is not None:
        parts.append((c - c.mean(axis=1, keepdims=True))[:, :, None])
    return np.concatenate(parts, axis=2).reshape(theta.shape[0], -1)


def diagnose_truth(
    samples: Array,
    weights: Array,
    truth: Array,
    spec: ModelSpec,
    features: Array,
    *,
    user: str = "oracle",
    prior_samples: Array | None = None,
    prior_bound: float = PAPER_BOUND,
    thresholds: DiagnosisThresholds | None = None,
    max_queries: int = 5000,
) -> TruthDiagnosis:
    """Say why the posterior (samples (M, P), weights (M,)) of ``truth`` (P,) is far from it.

    features: the database (N, 2**(s+1) − 1, d) the queries were chosen from (every
    ``N // max_queries``-th query is used). Findings, in this order:

    * ``unidentifiable``: two true modes nearly identical on the database (cos(w_i*, w_j*) ≥
      ``same_modes_cos``, or they answer fewer than ``min_disagreement`` of its sub-queries
      differently — for ``user="noisy"``, their choice probabilities differ by less than that on
      average), or a true mode is in use on fewer than ``min_mode_share`` of its transitions (eq.
      3; the oracle's more probable mode, the noisy user's probability), so never observed;
    * ``label switching``: the truth with its modes relabelled has a mean r(w) better by
      ``switch_margin`` (the posterior learned the modes, under each other's names), or the
      posterior mixes both labellings (posterior means alike and not shrunk to 0 — each
      ‖E[w_j]‖ ≥ 0.5 E‖w_j‖ — while in the samples the modes differ);
    * ``weak label order`` (k = 2): flipping the sign of the truth's α_1[0] — the mirror image of
      the truth under the label order α_1[0] > 0, with its modes renamed — changes the more
      probable mode after fewer than ``weak_label_gap`` of the database's transitions (for
      ``user="noisy"``: changes the mode probabilities by less than that on average). The
      answers then say little about which mode is mode 1: the label order names the modes of
      this truth only weakly (it stays identifiable; the finding explains label switching);
    * ``learned up to naming``: once every sample takes one naming of its modes
      (:func:`align_naming`, no truth involved) and the truth its best relabelling, every r
      is at least ``named_r`` and the mean r (w and α) is ``switch_margin`` better than as
      learned:
      the modes were learned, what the answers leave open is only which one is called mode 1
      (``r_up_to_naming``; ``naming`` says how open that still is and how much the database's
      most informative query could say about it, :func:`naming_information`);
    * ``mode collapse``: in the posterior samples the modes' w nearly coincide (mean cos ≥
      ``collapse_cos``) although the true modes differ;
    * ``alpha at prior``: the posterior spread of α (and b) is still ``stuck_spread`` or more
      of the prior's (``prior_samples`` (n, P), default 20 000 draws of the bounded prior with
      norm bound ``prior_bound``, the run's).
    """
    th = thresholds or DiagnosisThresholds()
    samples, truth = np.asarray(samples, dtype=float), np.asarray(truth, dtype=float)
    wts = np.asarray(weights, dtype=float) / np.sum(weights)
    k = spec.modes
    r = alignment(samples, truth, spec, wts)
    best, r_best = _best_relabelling(samples, wts, truth, spec, r)
    r_named = r_up_to_naming(samples, wts, truth, spec)
    cos_s, cos_m, concentration = _posterior_modes(samples, wts, spec)
    diag = TruthDiagnosis(
        r=r,
        r_relabelled=r_best,
        r_up_to_naming=r_named,
        relabelling=best,
        posterior_cos_w=cos_s,
        posterior_mean_cos_w=cos_m,
        posterior_concentration=concentration,
        alpha_spread=_alpha_spread(samples, wts, spec, prior_samples, prior_bound),
        **_truth_on_database(truth, spec, features, max_queries, user),
    )
    if k > 1:
        diag.naming = naming_information(samples, wts, spec, features, max_queries=max_queries)
        diag.findings = _findings(diag, th, user)
    return diag


def r_up_to_naming(samples: Array, weights: Array, truth: Array, spec: ModelSpec) -> dict:
    """r (eq. 12) once the samples take one naming of their modes (:func:`align_naming`,
    truth-free) and the truth the relabelling of its modes that fits them best (highest mean
    r(w)): how well the modes were learned, whatever each is called."""
    wts = np.asarray(weights, dtype=float) / np.sum(weights)
    aligned = align_naming(samples, wts, spec)
    _, r = _best_relabelling(aligned, wts, truth, spec, alignment(aligned, truth, spec, wts))
    return r


def _best_relabelling(
    samples: Array, wts: Array, truth: Array, spec: ModelSpec, r: dict[str, float]
) -> tuple[tuple[int, ...], dict[str, float]]:
    """The relabelling of the truth's modes with the highest mean r(w), and its r."""
    w_cols = [f"w{j + 1}" for j in range(spec.modes)]
    best, r_best = tuple(range(spec.modes)), r
    for order in itertools.permutations(range(spec.modes)):
        cand = alignment(samples, relabel(truth, spec, order), spec, wts)
        if np.mean([cand[c] for c in w_cols]) > np.mean([r_best[c] for c in w_cols]):
            best, r_best = order, cand
    return best, r_best


def _posterior_modes(samples: Array, wts: Array, spec: ModelSpec) -> tuple[float, float, float]:
    """Largest mean cos(w_i, w_j) over samples, largest cos(E[w_i], E[w_j]), and the smallest
    ‖E[w_j]‖ / E‖w_j‖ (near 0 for a posterior still near the prior)."""
    k, d = spec.modes, spec.features
    w_s = unpack(samples, k, d)[0]  # (M, k, d)
    pairs = list(itertools.combinations(range(k), 2))
    cos_s = max((float(wts @ _cos(w_s[:, i], w_s[:, j])) for i, j in pairs), default=0.0)
    mean_w = (wts @ w_s.reshape(len(wts), -1)).reshape(k, d)
    cos_m = max((float(_cos(mean_w[i], mean_w[j])) for i, j in pairs), default=0.0)
    size = np.maximum(wts @ np.linalg.norm(w_s, axis=-1), 1e-12)
    return cos_s, cos_m, float(np.min(np.linalg.norm(mean_w, axis=-1) / size))


def _findings(diag: TruthDiagnosis, th: DiagnosisThresholds, user: str) -> list[str]:
    """The findings of :func:`diagnose_truth`, in its order (k ≥ 2)."""
    out = []
    gap = diag.truth_disagreement if user == "oracle" else diag.truth_choice_gap
    if (
        diag.truth_cos_w >= th.same_modes_cos
        or gap < th.min_disagreement
        or min(diag.truth_mode_share) < th.min_mode_share
    ):
        out.append("unidentifiable")
    w_cols = [c for c in diag.r if c.startswith("w")]
    gain = np.mean([diag.r_relabelled[c] - diag.r[c] for c in w_cols])
    # Mixed labellings: the modes' posterior means alike although the samples' modes differ,
    # and the means not shrunk to 0 (a posterior still near the prior has means ≈ 0).
    mixed = (
        diag.posterior_mean_cos_w >= th.collapse_cos
        and diag.posterior_cos_w < 0.5 * th.collapse_cos
        and diag.posterior_concentration >= th.mixed_concentration
    )
    if gain >= th.switch_margin or mixed:
        out.append("label switching")
    if diag.truth_label_gap < th.weak_label_gap:
        out.append("weak label order")
    named_gain = np.mean([diag.r_up_to_naming[c] - diag.r[c] for c in diag.r])  # w and α
    if named_gain >= th.switch_margin and min(diag.r_up_to_naming.values()) >= th.named_r:
        out.append("learned up to naming")
    if diag.posterior_cos_w >= th.collapse_cos and diag.truth_cos_w < th.collapse_cos:
        out.append("mode collapse")
    if diag.alpha_spread >= th.stuck_spread:
        out.append("alpha at prior")
    return out


def _cos(a: Array, b: Array) -> Array:
    """Cosine between the last axes of a and b (0 where a vector is 0)."""
    num = np.sum(a * b, axis=-1)
    den = np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1)
    return np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)


def _truth_on_database(
    truth: Array, spec: ModelSpec, features: Array, max_queries: int, user: str
) -> dict:
    """How distinguishable the truth's modes are on the database's sub-queries.

    A mode's share is that of the transitions (from the initial law π, exact for a rows-equal
    G) after which it is the more probable one (oracle users) or its mean probability (noisy).
    """
    k, d = spec.modes, spec.features
    step = max(1, features.shape[0] // max_queries)
    feats = np.asarray(features[::step], dtype=float)
    internal = np.arange(2**spec.subqueries - 1)
    delta = (feats[:, 2 * internal + 1] - feats[:, 2 * internal + 2]).reshape(-1, d)
    phi = feats[:, internal].reshape(-1, d)
    theta = truth[None]
    w, alpha = unpack(theta, k, d)
    util = delta @ w[0].T  # (n, k): w_j*·Δφ
    pairs = list(itertools.combinations(range(k), 2))
    cos_w = max((float(_cos(w[0, i], w[0, j])) for i, j in pairs), default=0.0)
    disagree = min(
        (float(np.mean((util[:, i] > 0) != (util[:, j] > 0))) for i, j in pairs), default=1.0
    )
    p = sigmoid(util)
    gap = min((float(np.mean(np.abs(p[:, i] - p[:, j]))) for i, j in pairs), default=1.0)
    bias = mode_biases(theta, spec)
    marginal = _mode_marginal(phi, alpha, spec, bias)
    if user == "oracle":
        share = np.mean(np.argmax(marginal, axis=1)[:, None] == np.arange(k), axis=0)
    else:
        share = marginal.mean(axis=0)
    label_gap = float("inf")
    if k == 2:  # the mirror image under the label order, in the truth's names: −α_1[0]
        flipped = alpha.copy()
        flipped[..., 0] *= -1.0
        other = _mode_marginal(phi, flipped, spec, bias)
        if user == "oracle":
            label_gap = float(np.mean(np.argmax(marginal, 1) != np.argmax(other, 1)))
        else:
            label_gap = float(np.mean(np.abs(marginal[:, 0] - other[:, 0])))
    return {
        "truth_cos_w": cos_w,
        "truth_disagreement": disagree,
        "truth_choice_gap": gap,
        "truth_mode_share": [float(x) for x in share],
        "truth_label_gap": label_gap,
    }


def _mode_marginal(phi: Array, alpha: Array, spec: ModelSpec, bias: Array | None) -> Array:
    """(n, k): the probability of each mode after parent features φ (n, d), from π."""
    T = transition_matrices(phi, mode_utilities(alpha), spec.G, bias)[:, 0]
    return np.einsum("j,njl->nl", spec.initial, T)


def _alpha_spread(
    samples: Array, wts: Array, spec: ModelSpec, prior: Array | None, bound: float
) -> float:
    """Mean over α's (and b's) entries of the posterior sd divided by the prior's."""
    lo = spec.modes * spec.features
    if spec.n_params == lo:
        return 0.0
    if prior is None:
        prior = BoundedUniformPrior(spec, bound).sample(np.random.default_rng(0), 20_000)
    post = samples[:, lo:]
    mean = wts @ post
    post_sd = np.sqrt(wts @ (post - mean) ** 2)
    prior_sd = np.asarray(prior, dtype=float)[:, lo:].std(axis=0)
    return float(np.mean(post_sd / np.where(prior_sd > 0, prior_sd, 1.0)))
