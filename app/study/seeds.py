"""The seeded random number generators of a participant, by purpose.

Every random draw of a participant comes from ``participant_rng(seed, purpose, *index)``, a
NumPy Generator seeded by ``SeedSequence([seed, purpose, *index])``, so a session replays.
"""

from __future__ import annotations

import numpy as np

PURPOSE_SAMPLER, PURPOSE_SELECT, PURPOSE_SIDE, PURPOSE_RATING, PURPOSE_PRACTICE = 1, 2, 3, 4, 5
PURPOSE_CONDITION = 6
PURPOSE_PRIOR = 7  # the prior sample, shared by every participant (not seeded by theirs)
PURPOSE_WEAK = 8  # the option a query continues with after "about the same"
PURPOSE_ATTENTION = 101  # participant_rng purposes of the checks (apart from learning's)
PURPOSE_COMPREHENSION = 102
CHOICES = ("A", "B")
SAME = "S"  # the answer "about the same" (studies with weak_answers on)


def participant_rng(seed: int, purpose: int, *index: int) -> np.random.Generator:
    """The Generator of one purpose (and iteration) of one participant."""
    return np.random.default_rng(np.random.SeedSequence([seed, purpose, *index]))


def continued_option(seed: int, query_index: int, subquery: int, choice: str) -> str:
    """The option ("A" or "B") the query continued with after ``choice``: the choice itself,
    or after "about the same" (``SAME``) A or B drawn 50/50 from the participant's seed."""
    if choice != SAME:
        return choice
    return CHOICES[int(participant_rng(seed, PURPOSE_WEAK, query_index, subquery).integers(2))]
