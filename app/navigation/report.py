"""The credibility report of a navigation query database.

``credibility(db)`` re-simulates every query (in chunks) and counts, over all segments:

- ``robot_overlaps`` / ``pedestrian_overlaps``: segments in which the robot's and a
  pedestrian's discs, or two pedestrians' discs, overlap in some state (gap < 0);
- ``robot_below_clearance`` / ``pedestrian_below_clearance``: segments closer than the build's
  clearances (``builder.ROBOT_CLEARANCE``, ``builder.PED_CLEARANCE``);
- ``robot_off_floor`` / ``pedestrians_off_floor``: segments in which an agent's disc leaves
  the floor (crosses a wall or leaves the hallway and its corridors);
- ``discontinuities``: nodes whose first state (any agent) differs from its parent's last;
- ``feature_mismatches``: segments whose re-computed features differ from the stored ones by
  more than 1e-9;
- ``near_duplicates``: sub-queries whose options lie closer than the build's threshold.

Every count is 0 for a credible database. ``check_segments`` runs the per-segment checks on
any trajectories (tests feed it hand-made ones). ``report(db)`` adds the counts per family and
manoeuvre and gap quantiles; ``markdown`` formats it.
"""

from __future__ import annotations

import numpy as np

from app.driving.querydb import near_duplicate_pairs
from app.navigation import pedestrians as pd
from app.navigation import robot as rb
from app.navigation.builder import PED_CLEARANCE, ROBOT_CLEARANCE
from app.navigation.simulate import raw_features, segment_checks

CHUNK = 500
CHECKS = (
    "robot_overlaps",
    "pedestrian_overlaps",
    "robot_below_clearance",
    "pedestrian_below_clearance",
    "robot_off_floor",
    "pedestrians_off_floor",
)


def check_segments(robot: np.ndarray, peds: np.ndarray) -> dict[str, np.ndarray]:
    """Per-segment violations of segments (..., T+1, 4) and (..., P, T+1, ≥3): bool arrays
    named as ``CHECKS``, plus the smallest gaps ``robot_gap`` / ``ped_gap`` (m)."""
    c = segment_checks(np.asarray(robot, dtype=float), np.asarray(peds, dtype=float))
    return {
        "robot_overlaps": c["robot_gap"] < 0,
        "pedestrian_overlaps": c["ped_gap"] < 0,
        "robot_below_clearance": c["robot_gap"] < ROBOT_CLEARANCE,
        "pedestrian_below_clearance": c["ped_gap"] < PED_CLEARANCE,
        "robot_off_floor": ~c["robot_on_floor"],
        "pedestrians_off_floor": ~c["peds_on_floor"],
        "robot_gap": c["robot_gap"],
        "ped_gap": c["ped_gap"],
    }


def _discontinuities(robot: np.ndarray, peds: np.ndarray) -> np.ndarray:
    """(m, nodes − 1) bool: node n > 0 does not start where its parent ends."""
    child = np.arange(1, robot.shape[1])
    par = (child - 1) // 2
    jump_r = np.abs(robot[:, child][:, :, 0] - robot[:, par][:, :, -1]).max(axis=-1)
    jump_p = np.abs(peds[:, child][:, :, :, 0] - peds[:, par][:, :, :, -1]).max(axis=(-2, -1))
    return (jump_r > 0) | (jump_p > 0)


def credibility(db) -> dict:
    """Counts of every check (module docstring) over all segments of ``db``, with per-segment
    arrays ``robot_gap`` / ``ped_gap`` (N, nodes) and the flags per check (N, nodes)."""
    parts: dict[str, list] = {k: [] for k in (*CHECKS, "robot_gap", "ped_gap")}
    jumps, mismatch = 0, 0
    for lo in range(0, len(db), CHUNK):
        rows = slice(lo, min(lo + CHUNK, len(db)))
        tree = db.trees_states(rows)
        checks = check_segments(tree.robot, tree.peds)
        for k in parts:
            parts[k].append(checks[k])
        jumps += int(_discontinuities(tree.robot, tree.peds).sum())
        diff = np.abs(raw_features(tree.robot, tree.peds, tree.controls) - db.raw_features[rows])
        mismatch += int((diff.max(axis=-1) > 1e-9).sum())
    flags = {k: np.concatenate(v) for k, v in parts.items()}
    dup = near_duplicate_pairs(db.raw_features, db.feature_std, db.min_option_distance)
    counts = {k: int(flags[k].sum()) for k in CHECKS}
    counts |= {"discontinuities": jumps, "feature_mismatches": mismatch,
               "near_duplicates": int(dup.sum())}  # fmt: skip
    return {"segments": int(db.raw_features.shape[0] * db.n_nodes), "counts": counts,
            "flags": flags}  # fmt: skip


def _quantiles(x: np.ndarray) -> dict[str, float]:
    qs = (0.0, 0.01, 0.05, 0.5)
    return {f"q{int(q * 100)}": float(np.quantile(x, q)) for q in qs}


def report(db) -> dict:
    """The JSON-able report: database, check counts, gap quantiles, families, manoeuvres."""
    c = credibility(db)
    fam = np.bincount(db.family, minlength=len(pd.FAMILIES))
    man = np.bincount(db.manoeuvre.ravel(), minlength=len(rb.MANOEUVRES))
    return {
        "database": {
            "queries": len(db),
            "subqueries": db.subqueries,
            "seed": db.seed,
            "checksum": db.checksum,
            "segments": c["segments"],
        },  # fmt: skip
        "counts": c["counts"],
        "robot_gap": _quantiles(c["flags"]["robot_gap"]),
        "ped_gap": _quantiles(c["flags"]["ped_gap"]),
        "families": {k: int(v) for k, v in zip(pd.FAMILIES, fam, strict=True)},
        "manoeuvres": {k: int(v) for k, v in zip(rb.MANOEUVRES, man, strict=True)},
        "feature_std": {k: float(v) for k, v in zip(db.feature_names, db.feature_std, strict=True)},
    }


def summary_lines(rep: dict) -> list[str]:
    """The headline lines ``build-queries`` prints."""
    counts = ", ".join(f"{k} {v}" for k, v in rep["counts"].items())
    g, p = rep["robot_gap"], rep["ped_gap"]
    return [
        f"credibility (0 expected): {counts}",
        f"robot–person gap min/q1/median: {g['q0']:.3f} / {g['q1']:.3f} / {g['q50']:.3f} m; "
        f"person–person min/q1: {p['q0']:.3f} / {p['q1']:.3f} m",
    ]


def markdown(rep: dict) -> str:
    """The report as a Markdown page."""
    d = rep["database"]
    lines = [
        "# Navigation query database: credibility report",
        "",
        f"{d['queries']} queries, s = {d['subqueries']}, {d['segments']} segments, seed "
        f"{d['seed']}, checksum `{d['checksum']}`.",
        "",
        "| check (segments violating; 0 expected) | count |",
        "|---|---|",
        *(f"| {k} | {v} |" for k, v in rep["counts"].items()),
        "",
        "| smallest gap per segment (m) | min | q1 | q5 | median |",
        "|---|---|---|---|---|",
    ]
    for name in ("robot_gap", "ped_gap"):
        q = rep[name]
        lines.append(f"| {name} | {q['q0']:.3f} | {q['q1']:.3f} | {q['q5']:.3f} | {q['q50']:.3f} |")
    lines += ["", "| pedestrian family | queries |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in rep["families"].items()]
    lines += ["", "| robot manoeuvre | segments |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in rep["manoeuvres"].items()]
    lines += ["", "| feature | raw std |", "|---|---|"]
    lines += [f"| {k} | {v:.4g} |" for k, v in rep["feature_std"].items()]
    return "\n".join(lines) + "\n"
