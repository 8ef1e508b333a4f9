"""Simulated participants with known reward dynamics through a study's real HTTP flow.

Each simulated participant joins with the admin token (so it is marked ``simulated``), consents,
passes the instructions and practice, answers every sub-query as ``app.core.users``'s user
model would on the scaled features of the clips the API returns, and rates at random. After
each query its posterior is read back from the admin API and compared with the ground truth by
r (eq. 12), its modes in the one naming the study reports (``app.core.naming.reported_naming``,
as every figure of the study names them), with that naming's certainty. ``client`` is any
httpx-style client: a real server or the app in-process.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable, Sequence

import numpy as np

from app.core.metrics import alignment, parameter_labels
from app.core.model import ModelSpec, transition_matrices
from app.core.naming import reported_naming
from app.core.users import SimulatedUser, draw_ground_truth
from app.study.config import StudyConfig
from app.study.seeds import CHOICES, SAME
from app.study.session import checks
from app.web.dryrun.client import AdminApi, ParticipantApi
from app.web.dryrun.report import DryRunReport

CHECK_ACCURACY = 0.97  # the noisy user's chance of answering a check question right


class StepUser(SimulatedUser):
    """A SimulatedUser answering one sub-query at a time from the clips' features.

    Equivalent to ``SimulatedUser.answer`` on the query's tree: at each sub-query the mode
    moves by eq. 3 given the context (parent) clip, then options A/B are compared by eq. 2
    (with the study's weak answer, A / B / about the same by its threshold).
    """

    def start_query(self) -> None:
        """Draw the initial mode of a new hierarchical query."""
        self.mode = self._pick(self.spec.initial)

    def choose(self, context: np.ndarray, a: np.ndarray, b: np.ndarray, weak: bool = False) -> str:
        """Answer one sub-query given the scaled features (d,) of its context and options: "A",
        "B", or "S" (about the same) when the page offers it (``weak``) and the study's model
        has the weak answer (its threshold; a condition's own weak answer is not known here,
        so its sub-queries get A or B)."""
        T = transition_matrices(context, self.beta, self.spec.G)[0]
        self.mode = self._pick(T[self.mode])
        code = self._answer(a, b, self.mode, weak=weak and self.spec.weak)  # 2, 3: the same
        return SAME if code >= 2 else CHOICES[code]


class SimulatedSession(ParticipantApi):
    """One simulated participant driving the participant API through ``client``."""

    def __init__(self, client, slug: str, admin: AdminApi, user: StepUser) -> None:  # noqa: ANN001
        external_id = f"dry-run-{uuid.uuid4()}"
        params = {"dry_run": "1"}
        super().__init__(client, slug, external_id, params, admin_token=admin.token)
        self.admin, self.user = admin, user
        client.cookies.clear()  # each simulated participant is its own browser

    def start(self) -> dict:
        """Consent, leave the instructions (answering any comprehension questions), answer the
        practice at random; the learning state (or the screened-out one)."""
        state = self.act("consent", {"agree": True})
        while state["phase"] == "instructions" and "comprehension" in state["step"]:
            state = self.comprehend(state["step"]["comprehension"])
        if state["phase"] == "instructions":
            state = self.act("advance", {})
        if state["phase"] != "practice":
            return state
        choice = "A" if self.user.rng.random() < 0.5 else "B"
        return self.act("advance", {"choice": choice, "rt_ms": 1000})

    def right(self) -> bool:
        """Whether this answer to a check is right: always for the oracle, with probability
        ``CHECK_ACCURACY`` for the noisy user."""
        return self.user.kind == "oracle" or self.user.rng.random() < CHECK_ACCURACY

    def comprehend(self, comprehension: dict) -> dict:
        """Answer one attempt at the comprehension questions (``checks.COMPREHENSION``)."""
        correct = {q.id: q.correct for q in checks.COMPREHENSION}
        answers = {}
        for q in comprehension["questions"]:
            wrong = [o["id"] for o in q["options"] if o["id"] != correct[q["id"]]]
            answers[q["id"]] = correct[q["id"]] if self.right() else wrong[0]
        body = {"attempt": comprehension["attempt"], "answers": answers, "rt_ms": 5000}
        return self.act("comprehension", body)

    def check(self, step: dict) -> dict:
        """Answer an attention check: the option whose car leaves the road (or collides)."""

        def odd(clip: dict) -> bool:
            return clip.get("manoeuvre") == "drift_shoulder" or clip["collision"]["any"]

        expected = "A" if odd(step["options"]["A"]) else "B"
        choice = expected if self.right() else ("B" if expected == "A" else "A")
        body = {"check_index": step["check_index"], "choice": choice, "rt_ms": 1500}
        return self.act("checks", body)

    def answer(self, step: dict) -> tuple[dict, float]:
        """Answer the shown sub-query as the user model would; (new state, seconds)."""
        if step["subquery"] == 1:
            self.user.start_query()
        feats = [
            np.asarray(clip["features"]["scaled"], dtype=float)
            for clip in (step["context"], step["options"]["A"], step["options"]["B"])
        ]
        body = {
            "query_index": step["query_index"],
            "subquery": step["subquery"],
            "choice": self.user.choose(*feats, weak=bool(step.get("weak_answer"))),
            "rt_ms": 1200,
            "replays": 0,
        }
        t0 = time.perf_counter()
        state = self.act("answers", body)
        return state, time.perf_counter() - t0

    def rate(self, step: dict) -> dict:
        """Rate every clip of a rating item at random (1..7)."""
        ratings = {clip["id"]: int(self.user.rng.integers(1, 8)) for clip in step["clips"]}
        return self.act(
            "ratings", {"item_index": step["item_index"], "ratings": ratings, "rt_ms": 4000}
        )

    def posterior(self, iteration: int) -> tuple[np.ndarray, np.ndarray]:
        """The stored posterior samples (M, P) and weights after ``iteration`` queries."""
        path = f"/participants/{self.id}/posterior"
        data = self.admin.call("GET", path, params={"iteration": iteration})
        return np.asarray(data["samples"]), np.asarray(data["weights"])


def study_spec(admin: AdminApi, slug: str) -> ModelSpec:
    """The model of a study, read from the admin API."""
    data = admin.call("GET", f"/studies/{slug}")
    return StudyConfig.from_json(data["config"]).model_spec()


def run_dry_run(
    client,  # noqa: ANN001 - httpx.Client or starlette TestClient
    *,
    slug: str,
    admin_token: str,
    n: int,
    user: str = "oracle",
    queries: int | None = None,
    truths: Sequence[Sequence[float]] | None = None,
    rng: np.random.Generator,
    progress: Callable[[int], None] | None = None,
) -> DryRunReport:
    """Run ``n`` simulated participants through study ``slug``; r per query count (eq. 12)."""
    if user not in ("oracle", "noisy"):
        raise ValueError("user must be oracle or noisy")
    admin = AdminApi(client, admin_token)
    spec = study_spec(admin, slug)
    if truths is not None and len(truths) < n:
        raise ValueError(f"{len(truths)} ground truths given for {n} participants")
    report = DryRunReport(slug, user, parameter_labels(spec))
    for i in range(n):
        truth = np.asarray(truths[i], float) if truths is not None else draw_ground_truth(spec, rng)
        if truth.shape != (spec.n_params,):
            raise ValueError(f"a ground truth needs {spec.n_params} values")
        sim = SimulatedSession(client, slug, admin, StepUser(truth, spec, user, rng))
        report.participant_ids.append(sim.id)
        _run_one(sim, truth, spec, queries, report, i)
        if progress is not None:
            progress(i + 1)
    report.conditions = participant_conditions(admin, slug, report.participant_ids)
    return report


def participant_conditions(admin: AdminApi, slug: str, ids: list[str]) -> list[str | None]:
    """The condition of each of the simulated participants ``ids`` (the participants export)."""
    params = {"simulated": "true", "excluded": "true"}
    rows = admin.call("GET", f"/studies/{slug}/export/participants.json", params=params)
    by_id = {row["participant_id"]: row["condition"] for row in rows}
    return [by_id.get(pid) for pid in ids]


def _record_r(
    sim: SimulatedSession, truth: np.ndarray, spec: ModelSpec, it: int, report, i: int
) -> None:  # noqa: ANN001
    samples, weights = sim.posterior(it)
    named = reported_naming(samples, weights, spec)  # as the study reports the modes
    r = alignment(named.samples, truth, spec, named.weights)
    r_cols = {f"r_{k}": v for k, v in r.items()}
    report.rows.append(
        {"participant": i, "iteration": it, **r_cols, "naming_certainty": named.certainty}
    )


def _run_one(
    sim: SimulatedSession,
    truth: np.ndarray,
    spec: ModelSpec,
    queries: int | None,
    report: DryRunReport,
    i: int,
) -> None:
    state = sim.start()
    if state["phase"] != "learning":
        return  # screened out by the comprehension check
    total = state["progress"]["total"]
    limit = total if queries is None else min(queries, total)
    _record_r(sim, truth, spec, 0, report, i)
    while state["phase"] == "learning" and state["step"]["kind"] in ("subquery", "check"):
        step = state["step"]
        if step["kind"] == "check":  # an attention check: never part of the learning
            state = sim.check(step)
            continue
        if step["query_index"] >= limit:
            return  # stopped early on purpose (--queries below the study's N)
        state, seconds = sim.answer(step)
        report.answer_seconds.append(seconds)
        report.answer_participants.append(i)
        if step["subquery"] == spec.subqueries:
            _record_r(sim, truth, spec, step["query_index"] + 1, report, i)
    deadline = time.monotonic() + 600
    while state["phase"] == "rating":
        if state["step"]["kind"] == "preparing":  # a rating item being planned: read again
            time.sleep(0.05)
            state = sim.state(timeout=max(0.0, deadline - time.monotonic()))
            continue
        state = sim.rate(state["step"])
