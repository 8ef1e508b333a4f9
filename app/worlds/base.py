"""The world interface (issue 30): what a task gives the rest of the app.

The learning core only sees feature arrays; everything a participant sees and every check a
study runs comes from a *world*. A world is a module ``app.<name>.world`` exposing ``WORLD``, an
object with the attributes and methods of :class:`World`. A query database file records its
world in its metadata (key ``"world"``; files without it are driving databases, so every
existing driving file keeps its bytes and checksum), and a study gets its world from its
database (:func:`app.worlds.registry.load_query_database`).

Clip JSON formats (``clip["format"]``), one renderer each on the participant page
(``static/js/players.js`` picks the player by format):

- ``"rdyn-clip/1"``: a driving segment (``app.driving.clips``), drawn by ``clip.js``.
- ``"rdyn-topdown/1"``: any 2D top-down scene (:data:`TOPDOWN_FORMAT`, documented below),
  drawn by ``topdown.js``; the navigation world and imported trajectory databases use it.
- ``"rdyn-media/1"``: a video or an image sequence (:data:`MEDIA_FORMAT`), played by
  ``media.js``; imported media databases use it.

Every clip, whatever its format, carries ``dt`` (s per step), ``steps`` (so its duration is
``steps · dt``), ``t0`` (its start within its query), ``features`` ({names, raw, scaled}) and the
keys the app adds (``query``, ``node``, ``label``, ``id``).

``rdyn-topdown/1``: world coordinates in the world's units, x to the right, y up (drawn at
−y). Keys:

- ``bounds``: [x_min, y_min, x_max, y_max], the region always in view (fixed camera).
- ``scene``: {"polygons": [{"points": [[x, y], ...], "kind": str, "fill"?: css colour}],
  "lines": [{"points": [[x, y], ...], "kind": str, "dashed"?: bool, "stroke"?: css}]};
  kinds are free text; ``"wall"``, ``"floor"``, ``"obstacle"``, ``"zone"`` and ``"marking"``
  have default styles.
- ``agents``: [{"id": str, "role": "ego" | "other", "label"?: str (drawn beside it, e.g.
  "you"), "shape": {"kind": "circle", "radius": r} | {"kind": "rect", "length": l,
  "width": w}, "fill"?: css colour, "states": [[x, y, heading], ...] (steps + 1 rows;
  heading in radians from +x, counter-clockwise)}]. Exactly one agent has role "ego".
- optional ``caption``: one line shown under the clip.

``rdyn-media/1``: ``kind`` ("video" | "images"), ``src`` (a URL ``/media/{database
checksum}/{file}``, for "video"), ``frames`` (such URLs, for "images", shown ``1/fps`` s each),
``fps``, ``width`` and ``height`` (pixels, the aspect ratio), ``dt`` and ``steps`` as above
(duration ``steps · dt``). Optional ``segments``: a list of clips of this format (each with its
own ``kind``, ``src`` / ``frames``, ``fps``, ``dt``, ``steps``) played one after another as one
clip, e.g. a rating continuation joining several videos (``app.worlds.db_rating.join_clips``);
its ``steps · dt`` is their total and its own ``kind`` / ``src`` are the first segment's.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np

WORLD_KEY = "world"
"""The metadata key naming a query database's world; absent in driving files."""
DEFAULT_WORLD = "driving"
TOPDOWN_FORMAT = "rdyn-topdown/1"
MEDIA_FORMAT = "rdyn-media/1"
DRIVING_CLIP_FORMAT = "rdyn-clip/1"
RENDERERS = ("driving", "topdown", "media")


def world_of(metadata: dict) -> str:
    """The world a query database's metadata names (driving files name none)."""
    return str(metadata.get(WORLD_KEY, DEFAULT_WORLD))


@runtime_checkable
class QueryDb(Protocol):
    """A loaded query database of any world: what the learning core and the study use.

    ``features``: (N, nodes, d) scaled features in heap order (node 0 the shown context,
    nodes 2p + 1 / 2p + 2 the options A / B continuing node p); ``raw_features`` the same
    unscaled; ``subqueries`` s (nodes = 2^(s+1) − 1); ``checksum`` a SHA-256 over the content;
    ``world`` the world's name.
    """

    world: str
    features: np.ndarray
    raw_features: np.ndarray
    feature_names: tuple[str, ...]
    subqueries: int
    checksum: str

    def __len__(self) -> int: ...

    @property
    def n_nodes(self) -> int: ...

    def clip(self, query_index: int, node: int) -> dict:
        """The JSON-able clip of one node of one query (one of the formats above)."""
        ...

    def query_clips(self, query_index: int) -> list[dict]:
        """The clips of all nodes of one query, in heap order."""
        ...


class RatingPlan(Protocol):
    """A planned rating item: its database query (the demo shown first), the weight vector of
    each continuation by name, a plan per name whose ``clip()`` is the continuation's clip,
    and ``record`` (JSON-able: what planning did and whether its checks passed)."""

    db_query: int
    weights: dict[str, np.ndarray]
    plans: dict[str, Any]
    record: dict


class World(Protocol):
    """What a world gives the app (one object per world: ``app.<name>.world.WORLD``).

    Optional, looked up with ``getattr`` (``app.worlds.registry.warm_up``, ``practice_query``,
    ``world_block``): ``warm_up()`` (called once per process before serving; driving compiles
    its kernels), ``has_planner`` (bool, default False: ``plan_rating_item`` plans new clips
    rather than taking the database's, shown by ``rdyn worlds``), ``practice_query(db, *,
    skip)`` (the practice query a study gets when it asks for one to be chosen; default: the
    first query not in ``skip``) and ``for_database(db)`` (the ``{"name", "title", "renderer",
    "text"}`` of one database, e.g. an imported spec's own title and words; default: the
    world's attributes).
    """

    name: str
    """Short identifier: ``rdyn build-queries --world NAME``, the metadata's ``world``."""
    title: str
    """A few words for people ("Highway driving")."""
    description: str
    """One or two sentences for ``rdyn worlds`` and the study form."""
    renderer: str
    """One of :data:`RENDERERS`."""
    text: dict[str, str]
    """Words of this world, sent in the participant state (``world.text``; read by
    ``static/js/view-kit.js`` ``worldWords``) and used by the server. A driving page keeps its
    own words (the agent and task below are not read for it). Keys:

    - ``agent``: who "you" are ("the blue robot"): the legend reads "You (the blue robot)"
      ("You: …" when the agent has brackets of its own, "You" for "you").
    - ``task``: when it ends with "?" ("Which would you rather the robot do?"), the question
      the page asks (the heading, the status line and "Practice: which would you …?"); a
      statement ("The clips show …") goes before the hint under the heading instead, and the
      question is then "Which continuation do you prefer?".
    - ``instructions``: the instructions page's text of a study that keeps the default.
    - ``rating_prompt``: the rating scale's statement, sent as the rating step's ``prompt``
      (driving: "I would like to ride this car.").
    - ``preparing``: the clause of the "preparing" message while a rating item is planned
      ("Computing the clips of rating 2 from your answers: <preparing>. This takes …").
    - ``public_title``: the participants' title of a demo study (``rdyn demo``).
    - optional single words the page reads: ``question``, ``legend_ego``, ``legend_other``,
      ``rating_heading``, ``rating_item`` (docs/worlds.md).

    Missing keys fall back to neutral words (the server's and the page's)."""
    attention_checks: bool
    """Whether the study's attention checks can be built from this world's databases."""

    def load(self, path: str) -> QueryDb:
        """Read a database file of this world; raise ``ValueError`` naming the problem."""
        ...

    def plan_rating_item(
        self,
        db: QueryDb,
        w_hats: Sequence[np.ndarray],
        rng: np.random.Generator,
        *,
        allowed: np.ndarray,
        modes: Sequence[int] | None = None,
        restarts: int = 2,
    ) -> RatingPlan:
        """Plan a rating item from the learned ŵ_j (k, d) on the posterior's scale: worlds
        with a planner plan new continuations; others take, for each weight vector, the
        database continuation of the demo that scores best (``app.worlds.db_rating``)."""
        ...
