"""The result of a dry run: r per participant and query count (eq. 12, the modes in the naming
the study reports) with the naming certainty, answer times, the participants' conditions; its
tables and JSON view."""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np


@dataclass
class DryRunReport:
    """r per participant and query count, and response times of answers (seconds)."""

    slug: str
    user: str
    labels: list[str]
    # participant, iteration, r_<label>..., naming_certainty
    rows: list[dict] = field(default_factory=list)
    answer_seconds: list[float] = field(default_factory=list)
    participant_ids: list[str] = field(default_factory=list)
    answer_participants: list[int] = field(default_factory=list)  # whose answer each time is
    conditions: list[str | None] = field(default_factory=list)  # each participant's condition

    def mean_r(self, participants: set[int] | None = None) -> list[dict]:
        """Mean r and naming certainty across participants (all, or those in
        ``participants``) per query count."""
        rows = [r for r in self.rows if participants is None or r["participant"] in participants]
        out = []
        for it in sorted({row["iteration"] for row in rows}):
            group = [row for row in rows if row["iteration"] == it]
            means = {f"r_{v}": float(np.mean([g[f"r_{v}"] for g in group])) for v in self.labels}
            certainty = [g["naming_certainty"] for g in group if "naming_certainty" in g]
            means["naming_certainty"] = float(np.mean(certainty)) if certainty else None
            out.append({"iteration": it, "participants": len(group), **means})
        return out

    def queries_used(self) -> list[int]:
        """The queries each participant answered (fewer than N where the study's stopping
        rule ended learning early, or the dry run's ``queries`` stopped it)."""
        last: dict[int, int] = {}
        for row in self.rows:
            last[row["participant"]] = max(last.get(row["participant"], 0), row["iteration"])
        return [last[i] for i in sorted(last)]

    def timing(self, participants: set[int] | None = None) -> dict[str, float | None]:
        """Median and 90th percentile of the time per answer (s), of all participants or of
        those in ``participants``."""
        xs = np.asarray(
            [
                t
                for t, i in itertools.zip_longest(self.answer_seconds, self.answer_participants)
                if participants is None or i in participants
            ]
        )
        if not xs.size:
            return {"median": None, "p90": None, "n": 0}
        return {"median": float(np.median(xs)), "p90": float(np.quantile(xs, 0.9)), "n": xs.size}

    def by_condition(self) -> list[dict]:
        """Mean r per query count and the time per answer of each condition's participants
        (one group "(none)" when the study has no conditions)."""
        names = sorted({c or "" for c in self.conditions})
        out = []
        for name in names:
            mine = {i for i, c in enumerate(self.conditions) if (c or "") == name}
            out.append(
                {
                    "condition": name or "(none)",
                    "participants": len(mine),
                    "mean_r": self.mean_r(mine),
                    "timing": self.timing(mine),
                }
            )
        return out

    def table(self) -> str:
        """A Markdown table of mean r and naming certainty per query count, and the answer
        times."""
        head = "| queries | n | " + " | ".join(f"r {v}" for v in self.labels)
        lines = [head + " | naming certainty |", "|" + "---|" * (len(self.labels) + 3)]
        for row in self.mean_r():
            cells = " | ".join(f"{row[f'r_{v}']:.3f}" for v in self.labels)
            sure = row["naming_certainty"]
            cells += " | " + ("–" if sure is None else f"{sure:.2f}")
            lines.append(f"| {row['iteration']} | {row['participants']} | {cells} |")
        t = self.timing()
        if t["n"]:
            lines.append(
                f"\ntime per answer: median {t['median'] * 1000:.0f} ms, "
                f"p90 {t['p90'] * 1000:.0f} ms ({t['n']} answers)"
            )
        used = self.queries_used()
        if used:
            lines.append(
                f"queries per participant: mean {np.mean(used):.1f} "
                f"(fewest {min(used)}, most {max(used)})"
            )
        groups = self.by_condition()
        if len(groups) > 1:
            for group in groups:
                last = group["mean_r"][-1] if group["mean_r"] else None
                cells = (
                    ", ".join(f"r {v} {last[f'r_{v}']:.3f}" for v in self.labels) if last else ""
                )
                lines.append(
                    f"condition {group['condition']}: {group['participants']} participants"
                    + (f", after {last['iteration']} queries {cells}" if last else "")
                )
        return "\n".join(lines)

    def as_dict(self) -> dict:
        """JSON view: mean r table, per-participant rows, timing, participant ids."""
        return {
            "slug": self.slug,
            "user": self.user,
            "labels": self.labels,
            "mean_r": self.mean_r(),
            "rows": self.rows,
            "timing": self.timing(),
            "queries_used": self.queries_used(),
            "participant_ids": self.participant_ids,
            "conditions": self.conditions,
            "by_condition": self.by_condition(),
        }


def summary(report: DryRunReport) -> str:
    """The printed summary of a dry run."""
    return f"dry run of {report.slug!r}: {len(report.participant_ids)} {report.user} " + (
        f"participants\n\n{report.table()}"
    )
