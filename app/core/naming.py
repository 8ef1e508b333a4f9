"""The naming of a posterior's modes: relabelling samples and truths, one naming for every
sample (:func:`align_naming`, truth-free, as for label switching in mixture models), how
concentrated the modes are once named alike, how much a query could say about the naming
(:func:`naming_information`), and r up to naming (:func:`r_up_to_naming`).

Read by the query selection (:mod:`app.core.acquisition`), the experiment loop
(:mod:`app.core.experiment`) and the truth diagnosis (:mod:`app.experiments.truths`).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from app.core.kernel import FusedKernel, exact_scores
from app.core.metrics import alignment
from app.core.model import Array, ModelSpec, mode_biases, mode_utilities, pack, unpack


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


@dataclass(frozen=True)
class NamedPosterior:
    """A posterior in the one naming the product reports (:func:`reported_naming`)."""

    samples: Array  # (M, P): every sample renamed to the reported naming
    weights: Array  # (M,), normalised
    orders: Array  # (M, k): mode j of a sample here is its stored mode orders[m, j]
    certainty: float  # posterior weight of the reported naming: how sure which mode is which

    def mean(self) -> Array:
        """The posterior mean (P,) in the reported naming."""
        return self.weights @ self.samples

    def sd(self) -> Array:
        """The posterior standard deviation (P,) in the reported naming."""
        centred = self.samples - self.mean()
        return np.sqrt(np.maximum(self.weights @ (centred * centred), 0.0))


def reported_naming(samples: Array, weights: Array, spec: ModelSpec) -> NamedPosterior:
    """The posterior with every sample in one naming of its modes, as the product reports it.

    The samples take one naming (:func:`naming_alignment`, truth-free), and the modes are then
    named by the label order of the aligned mean (β_{1,1} > ... > β_{k,1}, the prior's order),
    so that "mode 1" is the mode whose mean utility has the largest first component.
    ``certainty`` is the posterior weight of the samples whose stored naming (the prior's
    label order, sample by sample) is the reported one. A posterior that holds one naming is
    returned as it is, with certainty 1.
    """
    samples = np.asarray(samples, dtype=float)
    wts = np.asarray(weights, dtype=float) / np.sum(weights)
    k = spec.modes
    if k == 1:
        return NamedPosterior(samples, wts, np.zeros((samples.shape[0], 1), dtype=np.intp), 1.0)
    orders = np.array(list(itertools.permutations(range(k))), dtype=np.intp)
    aligned, pick = naming_alignment(samples, wts, spec)
    beta = mode_utilities(unpack((wts @ aligned)[None], k, spec.features)[1])[0]
    final = np.argsort(-beta[:, 0], kind="stable")
    composed = orders[pick][:, final]  # mode j of the result = stored mode composed[m, j]
    same = np.all(composed == np.arange(k), axis=1)
    named = samples.copy()
    for order in orders:
        rows = np.all(composed == order, axis=1) & ~same
        if np.any(rows):
            named[rows] = relabel_samples(samples[rows], spec, tuple(order))
    certainty = 1.0 if same.all() else float(wts[same].sum())
    return NamedPosterior(named, wts, composed, certainty)


def naming_groups(samples: Array, weights: Array, spec: ModelSpec, rounds: int = 20) -> Array:
    """(M,): which renaming of its modes :func:`align_naming` gives each sample (see
    :func:`naming_alignment`)."""
    return naming_alignment(samples, weights, spec, rounds)[1]


def mode_concentration(samples: Array, weights: Array, spec: ModelSpec) -> float:
    """The smallest ‖E[w_j]‖ / E‖w_j‖ over the modes of the samples as they are named."""
    wts = np.asarray(weights, dtype=float) / np.sum(weights)
    return posterior_modes(np.asarray(samples, dtype=float), wts, spec)[2]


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


def r_up_to_naming(samples: Array, weights: Array, truth: Array, spec: ModelSpec) -> dict:
    """r (eq. 12) once the samples take one naming of their modes (:func:`align_naming`,
    truth-free) and the truth the relabelling of its modes that fits them best (highest mean
    r(w)): how well the modes were learned, whatever each is called."""
    wts = np.asarray(weights, dtype=float) / np.sum(weights)
    aligned = align_naming(samples, wts, spec)
    _, r = best_relabelling(aligned, wts, truth, spec, alignment(aligned, truth, spec, wts))
    return r


def best_relabelling(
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


def posterior_modes(samples: Array, wts: Array, spec: ModelSpec) -> tuple[float, float, float]:
    """Largest mean cos(w_i, w_j) over samples, largest cos(E[w_i], E[w_j]), and the smallest
    ‖E[w_j]‖ / E‖w_j‖ (near 0 for a posterior still near the prior)."""
    k, d = spec.modes, spec.features
    w_s = unpack(samples, k, d)[0]  # (M, k, d)
    pairs = list(itertools.combinations(range(k), 2))
    cos_s = max((float(wts @ cosine(w_s[:, i], w_s[:, j])) for i, j in pairs), default=0.0)
    mean_w = (wts @ w_s.reshape(len(wts), -1)).reshape(k, d)
    cos_m = max((float(cosine(mean_w[i], mean_w[j])) for i, j in pairs), default=0.0)
    size = np.maximum(wts @ np.linalg.norm(w_s, axis=-1), 1e-12)
    return cos_s, cos_m, float(np.min(np.linalg.norm(mean_w, axis=-1) / size))


def cosine(a: Array, b: Array) -> Array:
    """Cosine between the last axes of a and b (0 where a vector is 0)."""
    num = np.sum(a * b, axis=-1)
    den = np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1)
    return np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
