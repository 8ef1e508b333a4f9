"""The imported world (issue 30): a lab's own task, described by a spec (``rdyn import-queries``).

There is no simulator and no planner behind it: the clips are the researcher's (trajectories
drawn by the generic top-down player, or video / image sequences), and rating items take their
continuations from the database (``app.worlds.db_rating``). Attention checks are off.
``renderer`` is "topdown", the world's default; each clip's ``format`` says which player it
needs (``rdyn-topdown/1`` or ``rdyn-media/1``), and the page picks the player by clip format.
A database's spec gives its own title and may give its own words (``text``: agent, task,
instructions), which :meth:`ImportedWorld.for_database` puts over these neutral ones.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from app.imported.database import WORLD_NAME, ImportedDatabase
from app.worlds.base import MEDIA_FORMAT, RatingPlan

NEUTRAL_TEXT = {
    "agent": "you",
    "task": "The clips show two ways the task could go.",
    "instructions": "Each question shows a short clip of the task, then two ways it could go "
    "on. Watch both to the end and choose the one you prefer.",
    "rating_prompt": "I like this continuation.",
    "preparing": "the ways it could go on are chosen for you",
}


class ImportedWorld:
    """``WORLD`` of imported databases (``app.worlds.base.World``)."""

    name = WORLD_NAME
    title = "Imported task"
    description = (
        "A lab's own task: clips and features imported from its files (trajectories for the "
        "top-down player, or videos / image sequences) with `rdyn import-queries SPEC`."
    )
    renderer = "topdown"
    text = NEUTRAL_TEXT
    attention_checks = False
    has_planner = False  # rating items take the database's continuations

    def load(self, path: str) -> ImportedDatabase:
        """Read an imported database (``ImportedDatabaseError``, a ValueError, if it is bad)."""
        return ImportedDatabase.load(path)

    def for_database(self, db: ImportedDatabase) -> dict:
        """The participant state's ``world`` block for one database: its spec's title and
        words (over the neutral ones; ``public_title`` defaults to the spec's title);
        ``renderer`` "media" when every clip is a video or image sequence (the page then shows
        no legend of agents), else "topdown" (clips carry their format either way)."""
        title = getattr(db, "title", None) or self.title
        text = {**self.text, "public_title": title, **(getattr(db, "text", None) or {})}
        sources = getattr(db, "sources", None) or [[{}]]
        media = all(c.get("format") == MEDIA_FORMAT for query in sources for c in query)
        renderer = "media" if media else self.renderer
        return {"name": self.name, "title": title, "renderer": renderer, "text": text}

    def plan_rating_item(
        self,
        db: ImportedDatabase,
        w_hats: Sequence[np.ndarray],
        rng: np.random.Generator,
        *,
        allowed: np.ndarray,
        modes: Sequence[int] | None = None,
        restarts: int = 2,
    ) -> RatingPlan:
        """Rating items from the database's own continuations (``app.worlds.db_rating``)."""
        from app.worlds.db_rating import plan_from_database

        return plan_from_database(db, w_hats, rng, allowed=allowed, modes=modes, restarts=restarts)


WORLD = ImportedWorld()
