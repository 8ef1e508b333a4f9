"""The participant's learning steps: answer → posterior → next query or rating item.

| module | holds |
|---|---|
| ``steps.py`` | pending / compute / apply, on typed rows (no ORM object crosses ``compute``) |
| ``snapshots.py`` | the PosteriorSnapshot layout: encode, decode, ``samples_of(row)`` |
| ``posterior.py`` | the study prior, the SMC and its recomputation from answers |
| ``evidence.py`` | a participant's model evidence after the last query, and its row |
| ``runtime.py`` | ``LearningRuntime``: query databases, selectors, clips, processes, locks |
| ``selection.py`` | the locked selector and the first query drawn from the pool of the best |
| ``workers.py`` | the worker processes' supervisor (``ProcessSlots``) and their setup |
| ``inflight.py`` | the steps in flight past a request's deadline |

The package exports the steps; the turn that runs them (both locks in order, the
commit–work–apply loop) is ``app.study.session.turn``, above them: nothing here imports the
session or the researcher's side.
"""

from app.study.learning.snapshots import SNAPSHOT_COLUMNS, SnapshotRow
from app.study.learning.steps import (
    RatingItemRow,
    RatingWork,
    Result,
    SelectionRow,
    UpdateWork,
    answered_queries,
    apply,
    compute,
    exclude_of,
    finish,
    learning_length,
    new_subquery,
    pending_work,
    plan_rating_item,
    selections,
    snapshot_row,
)

__all__ = [
    "SNAPSHOT_COLUMNS",
    "RatingItemRow",
    "RatingWork",
    "Result",
    "SelectionRow",
    "SnapshotRow",
    "UpdateWork",
    "answered_queries",
    "apply",
    "compute",
    "exclude_of",
    "finish",
    "learning_length",
    "new_subquery",
    "pending_work",
    "plan_rating_item",
    "selections",
    "snapshot_row",
]
