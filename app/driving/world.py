"""The driving world behind the world interface (``app.worlds.base.World``, issue 30).

Highway driving as before issue 30: its databases (``app.driving.querydb``; files without a
``"world"`` metadata key), its clips (``rdyn-clip/1``), its rating-clip planner
(``app.driving.rating``), its attention checks and its compiled kernels' warm-up. Nothing here
changes a clip, a plan or a checksum: each method is the call the app made directly before.
The heavy modules are imported inside the methods, so naming the world costs nothing.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

INSTRUCTIONS = (
    "Each question first shows what happened so far, then two ways your car could continue, "
    "side by side. Watch both to the end (you may replay them), then choose the one you would "
    "rather be driven in. After your choice you see two continuations of it.\n\n"
    "What the clips show, seen from above:\n\n"
    '- Your car is the blue one labelled "you"; the orange car is another driver.\n'
    "- The view follows your car: it stays at the same height in the picture and the road "
    "moves past it, so a car that falls behind moves down.\n"
    "- The dark grey road has three lanes with dashed white lines between them and a solid "
    "white line along each side. Beyond that line is the light grey shoulder, which ends at a "
    "red dashed line; then grass.\n"
    "- When the other car is out of the picture, a small orange arrow at the top or bottom "
    "edge shows where it is."
)
"""The instructions page's default text (``StudyConfig.instructions_text``)."""


class DrivingWorld:
    """Highway driving: you ride in the blue car, another driver shares the road."""

    name = "driving"
    title = "Highway driving"
    description = (
        "A car on a three-lane highway with one other driver, seen from above; the features "
        "are road boundary, speed, lane centre, proximity and heading. Rating clips are "
        "planned for each learned reward (trajectory optimisation)."
    )
    renderer = "driving"
    text = {
        "agent": "the car you ride in",
        "task": "Which car would you rather ride in?",
        "instructions": INSTRUCTIONS,
        "rating_prompt": "I would like to ride this car.",
        "preparing": "each car's driving is planned for you",
        "public_title": "How people judge driving",
    }
    attention_checks = True
    has_planner = True

    def load(self, path: str) -> Any:  # noqa: ANN401 - a QueryDatabase (imported lazily)
        """``QueryDatabase.load``: raises ``QueryDatabaseError`` (a ``ValueError``)."""
        from app.driving.querydb import QueryDatabase

        return QueryDatabase.load(path)

    def plan_rating_item(
        self,
        db: Any,  # noqa: ANN401
        w_hats: Sequence[np.ndarray],
        rng: np.random.Generator,
        *,
        allowed: np.ndarray,
        modes: Sequence[int] | None = None,
        restarts: int = 2,
    ) -> Any:  # noqa: ANN401 - app.driving.rating.RatingPlan
        """``app.driving.rating.plan_rating_item`` on ŵ_j brought to the planner's penalty
        scale (``unit_scale``) from the posterior's scale."""
        from app.driving.rating import plan_rating_item, unit_scale

        w = unit_scale(np.asarray(w_hats, dtype=float))
        return plan_rating_item(db, list(w), rng, allowed=allowed, modes=modes, restarts=restarts)

    def practice_query(self, db: Any, *, skip: Sequence[int] = ()) -> int:  # noqa: ANN401
        """The practice query chosen when a study is saved: a clear choice
        (``app.driving.quality.clear_choice_query``)."""
        from app.driving.quality import clear_choice_query

        return clear_choice_query(db, skip=skip)

    def warm_up(self) -> float:
        """Load (or compile) every compiled function of the world (``app.driving.warm``)."""
        from app.driving.warm import warm_up

        return warm_up()


WORLD = DrivingWorld()
