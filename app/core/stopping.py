"""When a learning session has learned enough to stop asking (issue 29, item 4).

One rule for the simulations (``rdyn simulate --stop-*``) and the server's learning phase
(the ``stop_*`` study settings): after ``asked`` answered queries, with at least
``min_queries`` of them, stop

* ``"alpha_sd"``: once the posterior sd of every α component (in the reported naming of the
  modes, :func:`app.core.naming.reported_naming`, so a posterior holding both namings is not
  called unsure because of them) is below ``alpha_sd``; checked before the next selection;
* ``"information"``: once the selection's score of the best query — its expected information
  gain in nats with the ``information`` acquisition and target ``all`` — is below
  ``information``; so this check needs the next selection, whose query is then not asked.

The maximum number of queries is the caller's (``n_queries`` / ``--queries``). A threshold of
0 turns its criterion off; both 0: the rule never stops a session.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from app.core.model import Array, ModelSpec
from app.core.naming import NamedPosterior, reported_naming

REASONS = ("alpha_sd", "information")


@dataclass(frozen=True)
class StoppingRule:
    """Stop once enough is known (see the module's docstring); thresholds of 0 are off."""

    information: float = 0.0  # nats
    alpha_sd: float = 0.0
    min_queries: int = 1

    def __post_init__(self) -> None:
        for name in ("information", "alpha_sd"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"the stopping threshold {name} must be a number >= 0")
        if self.min_queries < 1:
            raise ValueError("the stopping rule needs min_queries >= 1")

    @property
    def active(self) -> bool:
        """Whether either criterion is on."""
        return self.information > 0 or self.alpha_sd > 0

    def alpha_reason(self, asked: int, alpha_sd: float) -> str | None:
        """Return "alpha_sd" if the posterior after ``asked`` answers is sure enough of α (its
        largest α sd is ``alpha_sd``), else None."""
        if asked < self.min_queries or not self.alpha_sd > 0:
            return None
        return "alpha_sd" if alpha_sd < self.alpha_sd else None

    def information_reason(self, asked: int, score: float) -> str | None:
        """Return "information" if the next best query (``score``, its expected information) is
        worth too little after ``asked`` answers, else None (NaN scores never stop)."""
        if asked < self.min_queries or not self.information > 0 or not math.isfinite(score):
            return None
        return "information" if score < self.information else None


def alpha_sd_max(samples: Array, weights: Array, spec: ModelSpec) -> float:
    """The largest posterior sd of an α component, the samples in the reported naming
    (0 for k = 1, which has no α)."""
    named = reported_naming(np.asarray(samples, dtype=float), np.asarray(weights), spec)
    return named_alpha_sd_max(named, spec)


def named_alpha_sd_max(named: NamedPosterior, spec: ModelSpec) -> float:
    """:func:`alpha_sd_max` of a posterior already in the reported naming."""
    kd = spec.modes * spec.features
    sd = named.sd()[kd : kd + (spec.modes - 1) * spec.features]
    return float(sd.max()) if sd.size else 0.0
