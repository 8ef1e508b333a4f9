"""The reward-dynamics model: parameters, mode transitions and answer probabilities (eqs. 2-9).

A hierarchical query with s sub-queries is a binary tree of ``2**(s+1) - 1`` trajectory
segments stored in heap order: node 0 is the demonstration q0, and the two options that
follow node n are node ``2n+1`` (option A) and ``2n+2`` (option B). Query features are an
array of shape (N, 2**(s+1) - 1, d).

An answer tuple (a_1, ..., a_s) with A=0, B=1 has index ``t = sum_i a_i * 2**(s-i)``, so
a_1 is the most significant bit; for s=2 the order is AA, AB, BA, BB. Its trajectory is the
leaf ``2**s - 1 + t`` of the tree.

Parameters of one sample are a flat vector theta = [w_1, ..., w_k, alpha_1, ..., alpha_{k-1}]
of length (2k-1)·d, where w_j are the reward weights of mode j and alpha_j = beta_j - beta_k
the mode-utility weights relative to the last mode (beta_k = 0). With the optional mode-utility
bias (``ModelSpec.mode_bias``, k >= 2) the vector ends with b_1, ..., b_{k-1} (b_k = 0), a
constant feature of the transition model: eq. 3's β_j·φ becomes β_j·φ + b_j.

Answer models beyond the paper's (both off by default, leaving every probability unchanged):

* a **lapse rate** ε (``ModelSpec.lapse``): with probability ε a sub-query is answered
  uniformly at random among the answers offered, so P(a_i | m_i = j) = (1 − ε)·p + ε/n with
  p the paper's eq. 2 and n = 2 (or 3 with the weak answer);
* the **weak answer** "about the same" (``ModelSpec.weak_threshold`` = δ > 0; Bıyık et al.,
  "Asking Easy Questions", CoRL 2019): P(A | j) = σ(w_j·Δ − δ), P(B | j) = σ(−w_j·Δ − δ) and
  P(same | j) = 1 − P(A | j) − P(B | j) = (1 − e^(−2δ))·σ(δ − w_j·Δ)·σ(δ + w_j·Δ), with
  Δ = φ_A − φ_B. After "same" the query continues with option A or B drawn 50/50 from the
  participant's seed, independent of θ. Answer codes per sub-query are then 0 = A, 1 = B,
  2 = same (continued with A), 3 = same (continued with B); an answer tuple has index
  t = Σ_i c_i 4**(s-i) among 4**s, and its probability includes the ½ of each continuation
  draw (so the 4**s probabilities sum to 1; the ½ is the same for every θ).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

Array = np.ndarray


@dataclass(frozen=True)
class ModelSpec:
    """The shape of a reward-dynamics model: modes k, features d, sub-queries s and prior G.

    ``G`` is the k×k row-stochastic transition prior of eq. 3; ``initial`` the distribution of
    the mode during q0 (eq. 4: the stationary distribution of G unless given). ``mode_bias``
    adds a constant b_j to every mode utility (b_k = 0, k − 1 more parameters, eq. 3 with a
    constant feature); off, the model is the paper's. ``lapse`` is the lapse rate ε and
    ``weak_threshold`` the perception threshold δ of the "about the same" answer (None: A/B
    answers only), see the module docstring.
    """

    modes: int
    features: int
    subqueries: int
    G: Array
    initial: Array
    mode_bias: bool = False
    lapse: float = 0.0
    weak_threshold: float | None = None

    @classmethod
    def create(
        cls,
        modes: int,
        features: int,
        subqueries: int,
        G: Array | None = None,
        initial: Array | None = None,
        mode_bias: bool = False,
        lapse: float = 0.0,
        weak_threshold: float | None = None,
    ) -> ModelSpec:
        """Validate and build a spec; G defaults to uniform, ``initial`` to G's stationary law."""
        if modes < 1 or features < 1 or subqueries < 1:
            raise ValueError("modes, features and subqueries must all be >= 1")
        if mode_bias and modes < 2:
            raise ValueError("a mode-utility bias needs at least 2 modes")
        G = np.full((modes, modes), 1.0 / modes) if G is None else np.asarray(G, dtype=float)
        validate_transition_prior(G, modes)
        pi = stationary_distribution(G) if initial is None else np.asarray(initial, dtype=float)
        if pi.shape != (modes,) or np.any(pi < 0) or not np.isclose(pi.sum(), 1.0):
            raise ValueError("initial mode distribution must be a probability vector of length k")
        spec = cls(modes, features, subqueries, G, pi / pi.sum(), bool(mode_bias))
        return spec.with_answer_model(lapse, weak_threshold)

    def with_answer_model(
        self, lapse: float = 0.0, weak_threshold: float | None = None
    ) -> ModelSpec:
        """This spec with lapse rate ε = ``lapse`` ∈ [0, 1) and the weak answer's threshold
        δ = ``weak_threshold`` > 0 (None: no weak answer; δ = 0 would give "same" probability
        0, and one such answer would rule out every θ); raises ValueError on others."""
        lapse = float(lapse)
        if not (np.isfinite(lapse) and 0.0 <= lapse < 1.0):
            raise ValueError(f"the lapse rate must be in [0, 1), got {lapse}")
        if weak_threshold is not None:
            weak_threshold = float(weak_threshold)
            if not (np.isfinite(weak_threshold) and weak_threshold > 0.0):  # δ = 0: P(same) = 0
                raise ValueError(f"the weak-answer threshold must be > 0, got {weak_threshold}")
        return replace(self, lapse=lapse, weak_threshold=weak_threshold)

    @property
    def weak(self) -> bool:
        """True when the "about the same" answer is offered (``weak_threshold`` is set)."""
        return self.weak_threshold is not None

    @property
    def n_codes(self) -> int:
        """Answer codes per sub-query: 2 (A, B), or 4 with the weak answer (A, B, same→A,
        same→B)."""
        return 4 if self.weak else 2

    @property
    def n_bias(self) -> int:
        """Number of mode-utility biases b_1..b_{k-1}: k - 1 with ``mode_bias``, else 0."""
        return self.modes - 1 if self.mode_bias else 0

    @property
    def n_params(self) -> int:
        """Length of one flat parameter vector: (2k - 1)·d, plus k - 1 with ``mode_bias``."""
        return (2 * self.modes - 1) * self.features + self.n_bias

    @property
    def n_nodes(self) -> int:
        """Trajectories per hierarchical query: 2**(s+1) - 1."""
        return 2 ** (self.subqueries + 1) - 1

    @property
    def n_answers(self) -> int:
        """Number of answer tuples per query: 2**s, or 4**s with the weak answer."""
        return self.n_codes**self.subqueries

    @property
    def rows_equal(self) -> bool:
        """True when every row of G is the same, so transitions forget the previous mode."""
        return bool(np.allclose(self.G, self.G[0][None, :]))

    def parameter_names(self) -> list[str]:
        """Names of the flat parameter vector's entries, e.g. ``w1[0]``, ``alpha1[4]``."""
        names = [f"w{j + 1}[{i}]" for j in range(self.modes) for i in range(self.features)]
        names += [f"alpha{j + 1}[{i}]" for j in range(self.modes - 1) for i in range(self.features)]
        return names + [f"b{j + 1}" for j in range(self.n_bias)]


def validate_transition_prior(G: Array, modes: int) -> None:
    """Raise ValueError unless G is a k×k row-stochastic matrix."""
    if G.shape != (modes, modes):
        raise ValueError(f"G must be {modes}x{modes}, got shape {G.shape}")
    if not np.all(np.isfinite(G)) or np.any(G < 0):
        raise ValueError("G must have finite, non-negative entries")
    if not np.allclose(G.sum(axis=1), 1.0, atol=1e-9):
        raise ValueError("G must be row-stochastic (every row sums to 1)")


def transition_prior(kind: str | Array, modes: int) -> Array:
    """A named transition prior G (eq. 3): "uniform", "identity", "band" or a given matrix.

    "band" lets a mode move only to itself and its neighbours (sequential modes), each
    reachable mode equally likely, as in the paper's G ∈ {0, 1/c} assumption.
    """
    if not isinstance(kind, str):
        G = np.asarray(kind, dtype=float)
    elif kind == "uniform":
        G = np.full((modes, modes), 1.0 / modes)
    elif kind == "identity":
        G = np.eye(modes)
    elif kind == "band":
        idx = np.arange(modes)
        G = (np.abs(idx[:, None] - idx[None, :]) <= 1).astype(float)
        G /= G.sum(axis=1, keepdims=True)
    else:
        raise ValueError(f"unknown transition prior {kind!r} (uniform, identity, band or a matrix)")
    validate_transition_prior(G, modes)
    return G


def stationary_distribution(G: Array) -> Array:
    """Stationary distribution π = πG of a row-stochastic G (eq. 4).

    Each closed communicating class of the chain has its own stationary law; when there are
    several (e.g. G = I) their average is returned, which for G = I is uniform. A designer who
    wants another one passes ``initial`` to :meth:`ModelSpec.create`.
    """
    k = G.shape[0]
    reach = (G > 0) | np.eye(k, dtype=bool)
    for _ in range(k):  # transitive closure
        reach = reach | ((reach.astype(int) @ reach.astype(int)) > 0)
    pi = np.zeros(k)
    classes = {tuple(np.flatnonzero(reach[i] & reach[:, i])) for i in range(k)}
    closed = [
        c for c in classes if not np.any(reach[list(c)][:, [j for j in range(k) if j not in c]])
    ]
    for c in closed:
        idx = list(c)
        sub = G[np.ix_(idx, idx)]
        A = np.vstack([sub.T - np.eye(len(idx)), np.ones((1, len(idx)))])
        b = np.zeros(len(idx) + 1)
        b[-1] = 1.0
        pi[idx] += np.linalg.lstsq(A, b, rcond=None)[0] / len(closed)
    pi = np.clip(pi, 0.0, None)
    return pi / pi.sum()


def unpack(theta: Array, modes: int, features: int) -> tuple[Array, Array]:
    """Split flat parameters (M, P) into w (M, k, d) and alpha (M, k-1, d).

    Entries after the first (2k-1)d (the mode biases, see :func:`mode_biases`) are ignored.
    """
    theta = np.asarray(theta)
    M = theta.shape[0]
    w = theta[:, : modes * features].reshape(M, modes, features)
    alpha = theta[:, modes * features : (2 * modes - 1) * features].reshape(M, modes - 1, features)
    return w, alpha


def mode_biases(theta: Array, spec: ModelSpec) -> Array | None:
    """The mode-utility constants c (M, k) = [b_1, ..., b_{k-1}, 0] of eq. 3 with the bias,
    or None when ``spec.mode_bias`` is off. theta: (M, P)."""
    if not spec.mode_bias:
        return None
    theta = np.asarray(theta)
    b = theta[:, (2 * spec.modes - 1) * spec.features :]
    return np.concatenate([b, np.zeros((theta.shape[0], 1), dtype=b.dtype)], axis=1)


def pack(w: Array, alpha: Array, bias: Array | None = None) -> Array:
    """Join w (M, k, d), alpha (M, k-1, d) and, with the mode bias, b (M, k-1) into flat
    parameters (M, P)."""
    M = w.shape[0]
    parts = [w.reshape(M, -1), alpha.reshape(M, -1)]
    if bias is not None:
        parts.append(np.asarray(bias, dtype=float).reshape(M, -1))
    return np.concatenate(parts, axis=1)


def mode_utilities(alpha: Array) -> Array:
    """beta (M, k, d) from alpha (M, k-1, d), with beta_k = 0."""
    zeros = np.zeros((alpha.shape[0], 1, alpha.shape[2]), dtype=alpha.dtype)
    return np.concatenate([alpha, zeros], axis=1)


def transition_matrices(phi: Array, beta: Array, G: Array, bias: Array | None = None) -> Array:
    """Mode-transition matrices of eq. 3 after a trajectory with features phi.

    phi: (..., d) features of the previously chosen trajectory (leading dims broadcast with M);
    beta: (M, k, d); G: (k, k); bias: None or the mode-utility constants (M, k) of
    :func:`mode_biases`, so that the utility of mode j is β_j·φ + b_j. Returns T with
    T[..., m, j0, j1] = P(m_i = j1 | m_{i-1} = j0).
    """
    u = np.einsum("...d,mkd->...mk", phi, beta)
    if bias is not None:
        u = u + bias
    u = u - u.max(axis=-1, keepdims=True)
    with np.errstate(divide="ignore"):
        logits = np.log(G)[None, :, :] + u[..., None, :]
    logits = logits - logits.max(axis=-1, keepdims=True)
    e = np.exp(logits)
    return e / e.sum(axis=-1, keepdims=True)


def sigmoid(x: Array) -> Array:
    """Numerically stable logistic function."""
    out = np.empty_like(x, dtype=float)
    pos = x >= 0
    out[pos] = 1.0 / (1.0 + np.exp(-x[pos]))
    ex = np.exp(x[~pos])
    out[~pos] = ex / (1.0 + ex)
    return out


def choice_probabilities(phi_a: Array, phi_b: Array, w: Array) -> Array:
    """P(answer A | mode j) of eq. 2 for every mode: σ(w_j·(φ_A − φ_B)).

    phi_a, phi_b: (..., d); w: (M, k, d). Returns (..., M, k).
    """
    return sigmoid(np.einsum("...d,mkd->...mk", phi_a - phi_b, w))


def outcome_probabilities(x: Array, spec: ModelSpec) -> Array:
    """P(code | mode) of one sub-query for every answer code, from x = w_j·(φ_A − φ_B).

    x: any shape; returns (..., ``spec.n_codes``) in code order, summing to 1 over the last
    axis: [P(A), P(B)] by eq. 2, or with the weak answer [P(A), P(B), P(same)/2, P(same)/2]
    (the ½: the continuation draw); each answer mixed with the lapse, (1 − ε)·p + ε/n.
    """
    if not spec.weak:
        pA = sigmoid(x)
        if spec.lapse:
            pA = (1.0 - spec.lapse) * pA + 0.5 * spec.lapse
        return np.stack([pA, 1.0 - pA], axis=-1)
    p = np.stack([sigmoid(x - spec.weak_threshold), sigmoid(-x - spec.weak_threshold)], -1)
    same = same_probability(x, spec.weak_threshold)[..., None]
    p = np.concatenate([p, same], axis=-1)
    if spec.lapse:
        p = (1.0 - spec.lapse) * p + spec.lapse / 3.0
    return np.concatenate([p[..., :2], 0.5 * p[..., 2:], 0.5 * p[..., 2:]], axis=-1)


def same_probability(x: Array, delta: float) -> Array:
    """P(same | mode) = 1 − σ(x − δ) − σ(−x − δ) = (1 − e^(−2δ)) σ(δ − x) σ(δ + x), without
    the cancellation of the first form."""
    return -np.expm1(-2.0 * delta) * sigmoid(delta - x) * sigmoid(delta + x)


def observed_probability(x: Array, weak: Array | bool, spec: ModelSpec) -> Array:
    """P(the given answer | mode) of sub-queries from x = w_j·(φ_chosen − φ_other).

    ``chosen`` is the option the query continued with (after "same": the drawn one, so the
    weak answer's probability includes the draw's ½); ``weak`` (broadcasting with x) marks
    sub-queries answered "same". Equals the matching entry of :func:`outcome_probabilities`.
    """
    if not spec.weak:
        p = sigmoid(x)
        return (1.0 - spec.lapse) * p + 0.5 * spec.lapse if spec.lapse else p
    strong = sigmoid(x - spec.weak_threshold)
    p = np.where(weak, same_probability(x, spec.weak_threshold), strong)
    if spec.lapse:
        p = (1.0 - spec.lapse) * p + spec.lapse / 3.0
    return np.where(weak, 0.5 * p, p)


def answer_probabilities(features: Array, theta: Array, spec: ModelSpec, chunk: int = 256) -> Array:
    """P(a_1..a_s | θ_m, q_n) for every answer tuple by the forward recursion of eq. 6.

    features: (N, 2**(s+1)-1, d) in heap order; theta: (M, P) with P = ``spec.n_params``
    ((2k-1)d, plus k-1 mode biases with ``spec.mode_bias``). Returns (N, M, ``n_answers``)
    (2**s, or 4**s with the weak answer), float64, each row summing to 1. Works in chunks of
    ``chunk`` queries to bound memory.
    """
    features = np.asarray(features, dtype=float)
    N = features.shape[0]
    out = np.empty((N, theta.shape[0], spec.n_answers))
    for start in range(0, N, chunk):
        sl = slice(start, min(start + chunk, N))
        out[sl] = _forward_tree(features[sl], theta, spec)
    return out


def _forward_tree(features: Array, theta: Array, spec: ModelSpec) -> Array:
    """Forward messages over the answer paths for one chunk; returns their masses
    (n, M, n_answers). A path's node is the trajectory it continued with; with the weak answer
    several paths share a node."""
    w, alpha = unpack(theta, spec.modes, spec.features)
    beta, bias = mode_utilities(alpha), mode_biases(theta, spec)
    n, M, c = features.shape[0], theta.shape[0], spec.n_codes
    branch = np.arange(c) % 2  # the option each code continues with
    f = np.broadcast_to(spec.initial, (n, M, 1, spec.modes))  # mode m_0 during q0
    nodes = np.zeros(1, dtype=np.int64)
    for _ in range(spec.subqueries):
        paths = nodes.size
        T = transition_matrices(features[:, nodes, :], beta, spec.G, bias)  # (n,p,M,k,k)
        T = T.transpose(0, 2, 1, 3, 4)  # (n, M, p, k, k)
        delta = features[:, 2 * nodes + 1, :] - features[:, 2 * nodes + 2, :]
        x = np.einsum("...d,mkd->...mk", delta, w).transpose(0, 2, 1, 3)  # (n, M, p, k)
        p = outcome_probabilities(x, spec)  # (n, M, p, k, c)
        g = np.einsum("nmcj,nmcjl->nmcl", f, T)
        f = np.stack([g * p[..., o] for o in range(c)], axis=3).reshape(n, M, paths * c, -1)
        nodes = (2 * nodes[:, None] + 1 + branch[None, :]).reshape(-1)
    return f.sum(axis=-1)


def answer_probabilities_factorised(features: Array, theta: Array, spec: ModelSpec) -> Array:
    """Fast path when every row of G is equal (the paper's k=2, uniform G case, eq. 9).

    Then the mode of sub-query i depends only on the previously chosen trajectory, and
    P(a) = Π_i Σ_j T_j(φ_{parent}) σ(±w_j·Δφ_i) (each factor mixed with the lapse). Same
    shapes and result as :func:`answer_probabilities`; with the weak answer the factors are
    those of :func:`weak_node_probabilities` (4**s answer tuples).
    """
    if not spec.rows_equal:
        raise ValueError("the factorised form needs a G whose rows are all equal")
    features = np.asarray(features, dtype=float)
    if spec.weak:
        return weak_leaf_probabilities(weak_node_probabilities(features, theta, spec))
    node_pA = _node_choice_probability(features, theta, spec)  # (N, M, internal)
    if spec.lapse:  # Σ_j T_j = 1, so the lapse mixes the marginal like each mode's answer
        node_pA = (1.0 - spec.lapse) * node_pA + 0.5 * spec.lapse
    return leaf_probabilities(node_pA, spec.subqueries)


def _node_choice_probability(features: Array, theta: Array, spec: ModelSpec) -> Array:
    """P(option A at internal node n) marginalised over the mode, for rows-equal G."""
    w, alpha = unpack(theta, spec.modes, spec.features)
    beta, bias = mode_utilities(alpha), mode_biases(theta, spec)
    internal = np.arange(2**spec.subqueries - 1)
    T = transition_matrices(features[:, internal, :], beta, spec.G, bias)[..., 0, :]  # (N,I,M,k)
    pA = choice_probabilities(
        features[:, 2 * internal + 1, :], features[:, 2 * internal + 2, :], w
    )  # (N, I, M, k)
    return (T * pA).sum(axis=-1).transpose(0, 2, 1)


def weak_node_probabilities(features: Array, theta: Array, spec: ModelSpec) -> Array:
    """P(code | node) (N, M, 2**s − 1, 4) of every internal node's sub-query marginalised over
    the mode, for a rows-equal G and the weak answer: Σ_j T_j(φ_n) P(code | j) with the codes
    of :func:`outcome_probabilities` (A, B, same→A, same→B; the lapse mixes the marginal, as
    Σ_j T_j = 1). Computed for P(A) and P(same) only; P(B) is the rest."""
    w, alpha = unpack(theta, spec.modes, spec.features)
    beta, bias = mode_utilities(alpha), mode_biases(theta, spec)
    internal = np.arange(2**spec.subqueries - 1)
    T = transition_matrices(features[:, internal, :], beta, spec.G, bias)[..., 0, :]  # (N,I,M,k)
    delta = features[:, 2 * internal + 1, :] - features[:, 2 * internal + 2, :]
    x = np.einsum("nid,mkd->nimk", delta, w)
    pA = (T * sigmoid(x - spec.weak_threshold)).sum(axis=-1)
    pS = (T * same_probability(x, spec.weak_threshold)).sum(axis=-1)
    if spec.lapse:
        pA, pS = ((1.0 - spec.lapse) * p + spec.lapse / 3.0 for p in (pA, pS))
    out = np.stack([pA, 1.0 - pA - pS, 0.5 * pS, 0.5 * pS], axis=-1)
    return out.transpose(0, 2, 1, 3)


def weak_leaf_probabilities(node_p: Array) -> Array:
    """Answer-tuple probabilities (..., 4**s) from P(code | node) (..., 2**s − 1, 4): the
    product along each path, a path after code c continuing at child 2n + 1 + c % 2."""
    s = int(np.log2(node_p.shape[-2] + 1))
    prob = np.ones(node_p.shape[:-2] + (1,), dtype=node_p.dtype)
    nodes = np.zeros(1, dtype=np.int64)
    for _ in range(s):
        prob = (prob[..., None] * node_p[..., nodes, :]).reshape(node_p.shape[:-2] + (-1,))
        nodes = (2 * nodes[:, None] + 1 + np.arange(4)[None, :] % 2).reshape(-1)
    return prob


def leaf_probabilities(node_pA: Array, subqueries: int) -> Array:
    """Answer-tuple probabilities (..., 2**s) from P(A) at each internal node (..., 2**s - 1)."""
    prob = np.ones(node_pA.shape[:-1] + (1,), dtype=node_pA.dtype)
    for depth in range(subqueries):
        first, count = 2**depth - 1, 2**depth
        p = node_pA[..., first : first + count]
        prob = np.stack([prob * p, prob * (1.0 - p)], axis=-1).reshape(
            node_pA.shape[:-1] + (2 * count,)
        )
    return prob


def path_nodes(answers: Array, subqueries: int) -> Array:
    """Tree nodes visited by answer tuples: (Q, s) answers in {0,1} -> (Q, s+1) node indices."""
    answers = np.asarray(answers, dtype=np.int64)
    nodes = np.zeros((answers.shape[0], subqueries + 1), dtype=np.int64)
    for i in range(subqueries):
        nodes[:, i + 1] = 2 * nodes[:, i] + 1 + answers[:, i]
    return nodes


def answer_index(answers: Array) -> Array:
    """Answer-tuple index t = Σ_i a_i 2**(s-i) of (Q, s) answers in {0, 1}."""
    answers = np.asarray(answers, dtype=np.int64)
    s = answers.shape[1]
    return answers @ (2 ** np.arange(s - 1, -1, -1))
