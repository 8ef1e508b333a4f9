"""Why a simulated truth was learned badly (:func:`diagnose_truth`, behind ``rdyn diagnose``):
findings from the posterior, the truth and the query database (docs/core.md explains each)."""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from app.core.metrics import alignment
from app.core.model import (
    Array,
    ModelSpec,
    mode_biases,
    mode_utilities,
    sigmoid,
    transition_matrices,
    unpack,
)
from app.core.naming import (
    NamingInformation,
    best_relabelling,
    cosine,
    naming_information,
    posterior_modes,
    r_up_to_naming,
)
from app.core.priors import PAPER_BOUND, BoundedUniformPrior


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
      (:func:`~app.core.naming.align_naming`, no truth involved) and the truth its best
      relabelling, every r is at least ``named_r`` and the mean r (w and α) is
      ``switch_margin`` better than as learned: the modes were learned, what the answers
      leave open is only which one is called mode 1 (``r_up_to_naming``; ``naming`` says how
      open that still is and how much the database's most informative query could say about
      it, :func:`~app.core.naming.naming_information`);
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
    best, r_best = best_relabelling(samples, wts, truth, spec, r)
    r_named = r_up_to_naming(samples, wts, truth, spec)
    cos_s, cos_m, concentration = posterior_modes(samples, wts, spec)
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
    cos_w = max((float(cosine(w[0, i], w[0, j])) for i, j in pairs), default=0.0)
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
