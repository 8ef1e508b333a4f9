"""The social-navigation world behind the world interface (``app.worlds.base.World``).

A robot (the participant's "you") crosses a hallway with pedestrians; its databases are
``app.navigation.querydb`` files (metadata ``"world": "navigation"``), its clips
``rdyn-topdown/1``. It has no planner: rating items take the database's best continuations
(``app.worlds.db_rating.plan_from_database``), and no attention checks.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

INSTRUCTIONS = (
    "Each question first shows what happened so far, then two ways the robot could continue, "
    "side by side. Watch both to the end (you may replay them), then choose the one you would "
    "rather see the robot do. After your choice you see two continuations of it.\n\n"
    "What the clips show, seen from above:\n\n"
    '- The robot is the blue disc labelled "you"; it is crossing a hallway from left to '
    "right, towards the dashed line at the far end. The small white tick shows where it "
    "faces.\n"
    "- The orange discs are people: some walk towards the robot or along the hallway, some "
    "cross it through the side doorways (a few run), some stop suddenly, some stand and talk.\n"
    "- Dark grey bars are walls; the light floor is the hallway and its side corridors."
)


class NavigationWorld:
    """Social navigation: a robot crossing a hallway among pedestrians."""

    name = "navigation"
    title = "Robot in a hallway"
    description = (
        "A mobile robot crosses a 14 m hallway with pedestrians (walking towards it, across "
        "it, running, stopping suddenly, in groups, standing), seen from above; the features "
        "are progress, proximity to people, passing side, stopping and effort. Rating clips "
        "are the database's best continuations."
    )
    renderer = "topdown"
    text = {
        "agent": "the blue robot",
        "task": "Which would you rather the robot do?",
        "instructions": INSTRUCTIONS,
        "rating_prompt": "I would like the robot to move like this.",
        "preparing": "the robot's ways to go on are chosen for you",
        "public_title": "How people judge a robot among pedestrians",
    }
    attention_checks = False
    has_planner = False

    def load(self, path: str) -> Any:  # noqa: ANN401 - a NavigationDatabase (imported lazily)
        """``NavigationDatabase.load``: raises ``NavigationDatabaseError`` (a ``ValueError``)."""
        from app.navigation.querydb import NavigationDatabase

        return NavigationDatabase.load(path)

    def plan_rating_item(
        self,
        db: Any,  # noqa: ANN401
        w_hats: Sequence[np.ndarray],
        rng: np.random.Generator,
        *,
        allowed: np.ndarray,
        modes: Sequence[int] | None = None,
        restarts: int = 2,
    ) -> Any:  # noqa: ANN401 - a RatingPlan
        """The database's best continuations (``app.worlds.db_rating.plan_from_database``)."""
        from app.worlds.db_rating import plan_from_database

        return plan_from_database(db, w_hats, rng, allowed=allowed, modes=modes, restarts=restarts)


WORLD = NavigationWorld()
