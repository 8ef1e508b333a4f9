"""A study's exports as one Psych-DS dataset (a ZIP): ``dataset_description.json`` (JSON-LD,
schema.org ``Dataset``, every column of every data file in ``variableMeasured``), one CSV per
export under ``data/`` named ``study-{slug}_{kind}_data.csv``, the configuration of every
config version under ``config/``, and ``codebook.md``.

Psych-DS keyword values are alphanumeric: the study's slug becomes its letters and digits
(``demo-study_2`` → ``demostudy2``; a slug with none becomes ``study``), and the export kinds
already are (participants, subqueries, ratings, posteriors, events, summary, checks). The rules this
package follows are written down in docs/dashboard.md and checked by tests/web/test_psychds.py.
"""

from __future__ import annotations

import json
import re
import tempfile
import zipfile
from collections.abc import Iterator
from datetime import UTC, datetime

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.study.cohort import Cohort
from app.study.learning.runtime import LearningRuntime
from app.study.models import Study, StudyConfigVersion
from app.study.research import exports

SCHEMA_VERSION = "Psych-DS 0.1.0"
DATA_FILE_RE = re.compile(r"^study-[a-zA-Z0-9]+_[a-zA-Z0-9]+_data\.csv$")
KINDS = exports.KINDS
ISO = "ISO 8601 date-time with its zone (UTC, +00:00)"

# column → (description, unit); the columns that depend on the study (features, parameters,
# variants) are described by ``describe``'s patterns.
COLUMNS: dict[str, tuple[str, str | None]] = {
    "study": ("the study's slug", None),
    "config_version": ("the study configuration version the participant joined with", None),
    "participant_id": ("the participant's id in this app (a UUID)", None),
    "external_id": ("the recruiter's participant id (e.g. Prolific PID), if given", None),
    "PROLIFIC_PID": ("Prolific participant id from the study URL", None),
    "STUDY_ID": ("Prolific study id from the study URL", None),
    "SESSION_ID": ("Prolific session id from the study URL", None),
    "workerId": ("MTurk worker id from the study URL", None),
    "assignmentId": ("MTurk assignment id from the study URL", None),
    "hitId": ("MTurk HIT id from the study URL", None),
    "condition": ("the between-subject condition the participant was assigned to", None),
    "simulated": ("True for a dry-run (simulated) participant", None),
    "kind": ("participant kind: real, pilot or simulated", None),
    "excluded": ("True when the participant is on the study's exclusion list", None),
    "phase": (
        "the participant's phase: consent, instructions, practice, learning, rating, done, "
        "declined, screened_out or timed_out",
        None,
    ),
    "state": (
        "started, in_progress, completed (finished; see completed), declined, screened_out, "
        "timed_out or abandoned (30 min idle)",
        None,
    ),
    "completed": (
        "True when the participant finished and is not excluded: the study's one definition "
        "of completed (dashboard, target size, analysis)",
        None,
    ),
    "seed": ("the participant's random seed (replays the session)", None),
    "user_agent": ("the browser's User-Agent when joining", None),
    "completion_code": ("the completion code shown at the end", None),
    "queries_answered": ("hierarchical queries fully answered", "queries"),
    "learning_stop": (
        "why the stopping rule ended the learning phase before the study's N queries "
        "(alpha_sd: every α component's posterior sd below the threshold; information: the "
        "best next query's expected information below it); empty when it ran to N",
        None,
    ),
    "created_at": (f"when the row was created, {ISO}", None),
    "consented_at": (f"when the participant consented, {ISO}", None),
    "finished_at": (f"when the participant finished, {ISO}", None),
    "last_seen_at": (f"the participant's last request, {ISO}", None),
    "started_at": (f"when the participant joined, {ISO}", None),
    "total_seconds": ("time from joining to finishing", "s"),
    "query_index": ("the hierarchical query's index (0 = the first)", None),
    "subquery": ("the sub-query within its query (1 = the first)", None),
    "db_query": ("the query's index in the study's query database", None),
    "left": (
        "the tree option (A = node 2p+1, B = node 2p+2 of context node p) drawn on the left, "
        "which the participant saw labelled A; the right one was labelled B",
        None,
    ),
    "choice": (
        "the option chosen as the model's tree option (A = node 2p+1, B = node 2p+2), the "
        "answer learning uses; not the label on screen (see choice_on_screen); S = about the "
        "same (studies with weak_answers on; the query then continued with chosen_clip)",
        None,
    ),
    "choice_on_screen": (
        "the label the participant clicked on screen: A (the left option) or B (the right "
        "one), or same (about the same); equals choice when left is A",
        None,
    ),
    "chosen_clip": (
        "the chosen clip as query:node (after about the same: the one the query continued "
        "with, drawn from the participant's seed)",
        None,
    ),
    "rt_ms": ("response time from showing the trial to the answer", "ms"),
    "replays": ("how often the participant replayed the clips", "replays"),
    "shown_at": (f"when the trial was shown, {ISO}", None),
    "answered_at": (f"when the trial was answered, {ISO}", None),
    "acquisition": ("how the query was selected (information, volume, random)", None),
    "selection_score": ("the acquisition function's score of the chosen query", None),
    "selection_seconds": ("server time to select the query", "s"),
    "item_index": ("the rating item's index (0 = the first)", None),
    "clip_id": ("the rated clip's opaque id", None),
    "position": ("the clip's position among the item's clips (0 = first shown)", None),
    "variant": ("what the clip was planned for: wj, wj_perturbed or random", None),
    "rating": ("the rating, 1 (not at all) to 7 (very much)", "points on a 1-7 scale"),
    "planning_seconds": ("server time to plan the rating item", "s"),
    "item_passed": (
        "whether every clip of the item passed the rating-clip checks (on the asphalt, within "
        "25 degrees, 0.01 clear of the other car, never reversing) and no two clips were near-"
        "identical (never a car length apart); empty for items planned before these checks",
        None,
    ),
    "item_redraws": (
        "how many drawn vectors (perturbed, random) were drawn again to pass the checks or to "
        "differ from the other clips, over the demos tried",
        "redraws",
    ),
    "item_demos": ("how many demos (q0 starts) planning tried for the item", "demos"),
    "iteration": ("queries answered when the posterior was computed (0 = the prior)", None),
    "n_samples": ("posterior samples M", "samples"),
    "seconds": ("server time to compute the posterior", "s"),
    "diagnostics": ("sampler diagnostics (R-hat, ESS, acceptance) as JSON", None),
    "trial_kind": ("the trial: subquery, rating, attention or comprehension", None),
    "trial_index": ("the trial's index: query, rating item or check index", None),
    "event_index": ("the event's place in its trial's log (0 = first)", None),
    "event_type": ("the event (e.g. play, ended, replay, focus, blur, visibility)", None),
    "t_ms": ("time of the event since the trial was shown", "ms"),
    "extra": ("the event's other fields as JSON", None),
    "posterior_iteration": ("the iteration of the final posterior summarised", None),
    "naming_certainty": (
        "how sure it is which mode is which: the posterior weight of the one naming of the "
        "modes that the mean_ and sd_ columns report (every sample's modes renamed alike, mode 1 "
        "the one whose mean alpha has the largest first component); 1 when every sample names "
        "the modes so",
        None,
    ),
    "log_evidence": (
        "log marginal likelihood of the participant's answers (all their queries) under the "
        "study's model (k modes switching by eq. 3), the bounded uniform prior; empty while "
        "learning",
        "nats",
    ),
    "log_evidence_one_mode": (
        "log marginal likelihood of the answers under one mode (k = 1: no switching possible)",
        "nats",
    ),
    "log_evidence_no_switch": (
        "log marginal likelihood of the answers under k modes that never switch within a "
        "query (transitions G = identity: a static mixture, one mode per query)",
        "nats",
    ),
    "log_bf_one_mode": (
        "log Bayes factor of the study's model against one mode (log_evidence minus "
        "log_evidence_one_mode); > 1 positive, > 2.3 strong evidence for several modes",
        "nats",
    ),
    "log_bf_no_switch": (
        "log Bayes factor of the study's model against no switching (log_evidence minus "
        "log_evidence_no_switch); > 1 positive, > 2.3 strong evidence for switching",
        "nats",
    ),
    "evidence_source": (
        "where log_evidence came from: sampler (the live SMC's estimate) or replay (an SMC run "
        "again from the stored answers and the participant's seed); the alternatives are "
        "always replayed from that seed",
        None,
    ),
    "before_naming_certainty": (
        "naming certainty (see naming_certainty) of the posterior before this query",
        None,
    ),
    "after_naming_certainty": (
        "naming certainty (see naming_certainty) of the posterior after this query",
        None,
    ),
    "checks_passed": (
        "checks passed: each attention check answered right, plus 1 when an attempt at the "
        "comprehension check had every question right (questions and attempts are not counted)",
        "checks",
    ),
    "checks_failed": (
        "checks failed: each attention check answered wrong, plus 1 when every allowed "
        "attempt at the comprehension check had a wrong answer (a retry still open: not counted)",
        "checks",
    ),
    "comprehension_attempts": ("attempts at the comprehension questions made", "attempts"),
    "check_kind": ("attention (a check among the queries) or comprehension (a question)", None),
    "check_index": (
        "attention: the check's number (0 = first); comprehension: attempt × questions + the "
        "question's place",
        None,
    ),
    "attempt": ("the attempt (0 = first; an attention check has one attempt)", None),
    "after_query": ("attention: queries answered before the check was shown", "queries"),
    "context_node": ("attention: the context node p of the check's sub-query", None),
    "question": ("attention: the question shown; comprehension: the question's id", None),
    "expected": (
        "the right answer: for attention the tree option (A = node 2p+1, B = node 2p+2) that "
        "drifts onto the shoulder; for comprehension the correct option's id",
        None,
    ),
    "expected_on_screen": ("attention: the label (A left, B right) of the right answer", None),
    "answer": (
        "the answer given: for attention the tree option chosen (as expected); for "
        "comprehension the chosen option's id; empty while unanswered",
        None,
    ),
    "answer_on_screen": ("attention: the label the participant clicked (A left, B right)", None),
    "correct": ("True when the answer equals expected (empty while unanswered)", None),
    "flags": ("flags raised on the session (suspicious patterns) as a JSON list", None),
    "exclusion_rule": ("why the participant is excluded: manual or the rule", None),
    "exclusion_reason": ("the exclusion's reason text", None),
}
ROLES = {"context": "the context (what happened so far) clip", "a": "option A", "b": "option B"}


def keyword(value: str) -> str:
    """A Psych-DS keyword value: the letters and digits of ``value`` (``study`` if none)."""
    return re.sub(r"[^a-zA-Z0-9]", "", value) or "study"


def data_file_name(slug: str, kind: str) -> str:
    """``data/study-{slug}_{kind}_data.csv`` with both keyword values made alphanumeric."""
    return f"data/study-{keyword(slug)}_{keyword(kind)}_data.csv"


def _parameter(name: str) -> str:
    """ "w1[speed]" → "reward weight w1 of feature speed"; "alpha1[2]" → "mode utility α1 of
    feature 2" (a database without feature names keeps the index)."""
    found = re.fullmatch(r"(w|alpha)(\d+)\[([^\]]+)\]", name)
    if not found:
        return name
    what = "reward weight w" if found[1] == "w" else "mode utility α"
    return f"{what}{found[2]} of feature {found[3]}"


def describe(column: str, features: list[str]) -> tuple[str, str | None] | None:
    """The description and unit of an export column (None if unknown)."""
    if column in COLUMNS:
        return COLUMNS[column]
    for role, what in ROLES.items():
        if column == f"{role}_clip":
            return f"{what} as query:node", None
        for f in features:
            if column == f"{role}_{f}":
                return f"scaled feature {f} of {what}", "scaled feature units"
    for f in features:
        if column == f"w_{f}":
            return f"the weight of feature {f} the clip was planned for", None
    prefixes = {
        "before_": "posterior mean before this query",
        "after_": "posterior mean after this query",
        "mean_": "posterior mean",
        "sd_": "posterior standard deviation",
    }
    naming = " (modes in the reported naming, see naming_certainty)"
    for prefix, what in prefixes.items():
        if column.startswith(prefix) and "[" in column:
            return f"{what} of {_parameter(column[len(prefix) :])}{naming}", None
    if column.startswith("rating_mean_"):
        variant = column[len("rating_mean_") :]
        return f"the participant's mean rating of {variant} clips", "points on a 1-7 scale"
    return None


def _property(column: str, features: list[str]) -> dict:
    found = describe(column, features) or (f"column {column} (undocumented)", None)
    out = {"@type": "PropertyValue", "name": column, "description": found[0]}
    if found[1]:
        out["unitText"] = found[1]
    return out


def config_versions(session: Session, study: Study) -> list[dict]:
    """Every stored configuration of ``study`` (the current one when none is stored)."""
    rows = session.scalars(
        select(StudyConfigVersion)
        .where(StudyConfigVersion.study_id == study.id)
        .order_by(StudyConfigVersion.version)
    ).all()
    if not rows:
        return [{"version": study.config_version, "changed": [], "config": study.config}]
    return [
        {
            "version": r.version,
            "changed": r.changed,
            "created_at": exports._plain(r.created_at),
            "config": r.config,
        }
        for r in rows
    ]


class Package:
    """The Psych-DS dataset of one study and cohort."""

    def __init__(
        self,
        *,
        sessions: sessionmaker[Session],
        resources: LearningRuntime,
        study: Study,
        cohort: Cohort,
        versions: list[dict],
    ) -> None:
        self.study, self.cohort, self.versions = study, cohort, versions
        self.jobs = {
            kind: exports.Export(sessions=sessions, resources=resources, study=study, kind=kind)
            for kind in KINDS
        }
        self.features = self.jobs["participants"].features
        self.world = self.jobs["participants"].db.world  # its database's (issue 30)

    def columns(self) -> dict[str, list[str]]:
        """Each data file's columns."""
        return {data_file_name(self.study.slug, k): job.columns() for k, job in self.jobs.items()}

    def description(self) -> dict:
        """``dataset_description.json``: JSON-LD of a schema.org Dataset."""
        seen: dict[str, dict] = {}
        for columns in self.columns().values():
            for column in columns:
                seen.setdefault(column, _property(column, self.features))
        config = self.study.config or {}
        kinds = ", ".join(self.cohort.kinds)
        excluded = "included" if self.cohort.include_excluded else "left out"
        return {
            "@context": "https://schema.org/",
            "@type": "Dataset",
            "name": config.get("public_title") or self.study.name,
            "schemaVersion": SCHEMA_VERSION,
            "description": (
                f"Reward Dynamics Lab study {self.study.slug!r}: hierarchical A/B {self.world} "
                f"queries, validation ratings and posteriors (participants: {kinds}; "
                f"excluded participants {excluded})."
            ),
            "dateCreated": datetime.now(UTC).isoformat(),
            "keywords": ["reward dynamics", "preference learning", "active learning"],
            "variableMeasured": list(seen.values()),
        }

    def codebook(self) -> str:
        """``codebook.md``: every data file's columns with description and unit."""
        lines = [
            f"# Codebook of {self.study.slug}",
            "",
            f"Psych-DS dataset ({SCHEMA_VERSION}). Timestamps are {ISO}. "
            f"Keyword values: study `{self.study.slug}` → `{keyword(self.study.slug)}`.",
        ]
        for name, columns in self.columns().items():
            lines += ["", f"## {name}", "", "| column | description | unit |", "|---|---|---|"]
            for column in columns:
                prop = _property(column, self.features)
                text = prop["description"].replace("|", "\\|")
                lines.append(f"| `{column}` | {text} | {prop.get('unitText', '')} |")
        lines += ["", "## config/", "", "One JSON file per configuration version."]
        return "\n".join(lines) + "\n"

    def write(self, target) -> None:  # noqa: ANN001 - a binary file object
        """Write the ZIP to ``target``."""
        with zipfile.ZipFile(target, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            zf.writestr("dataset_description.json", _json(self.description()))
            zf.writestr("codebook.md", self.codebook())
            for version in self.versions:
                zf.writestr(f"config/config-v{version['version']}.json", _json(version))
            for kind, job in self.jobs.items():
                name = data_file_name(self.study.slug, kind)
                with zf.open(name, "w") as out:
                    for line in exports.csv_lines(job.columns(), job.rows(self.cohort)):
                        out.write(line.encode("utf-8"))


def _json(data: object) -> str:
    return json.dumps(data, indent=2, ensure_ascii=False) + "\n"


def build(
    *,
    session: Session,
    sessions: sessionmaker[Session],
    resources: LearningRuntime,
    study: Study,
    cohort: Cohort,
) -> Iterator[bytes]:
    """Build the ZIP in a spooled temporary file and return its bytes in chunks."""
    package = Package(
        sessions=sessions,
        resources=resources,
        study=study,
        cohort=cohort,
        versions=config_versions(session, study),
    )
    session.commit()  # release SQLite's write lock: the rows are read in their own transactions
    spool = tempfile.SpooledTemporaryFile(max_size=32 * 2**20)  # noqa: SIM115 - closed below
    package.write(spool)
    spool.seek(0)

    def chunks() -> Iterator[bytes]:
        try:
            while block := spool.read(2**16):
                yield block
        finally:
            spool.close()

    return chunks()
