"""The participant's learning turn: answer → posterior → next query or rating item.

| module | holds |
|---|---|
| ``turn.py`` | the turn: both locks in order, the commit–work–apply loop (request and background) |
| ``steps.py`` | pending / compute / apply, on typed rows (no ORM object crosses ``compute``) |
| ``snapshots.py`` | the PosteriorSnapshot layout: encode, decode, ``samples_of(row)`` |
| ``posterior.py`` | seeded RNGs, the study prior, the SMC and its recomputation from answers |
| ``runtime.py`` | per-process caches and pools: query databases, selectors, clips, planners |

The package exports the steps; import ``turn`` as ``app.study.learning.turn`` (it reads the
state, whose module imports the steps).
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
    new_subquery,
    pending_work,
    plan_rating_item,
    selections,
    snapshot_row,
    waiting_for_item,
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
    "new_subquery",
    "pending_work",
    "plan_rating_item",
    "selections",
    "snapshot_row",
    "waiting_for_item",
]
