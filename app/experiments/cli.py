"""`rdyn simulate` and `rdyn summarize`: the paper's simulation experiments from the shell."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from app.core.acquisition import METHODS, TARGETS, AlphaTargeting, Screening
from app.core.experiment import (
    SAMPLERS,
    ExperimentConfig,
    ground_truths,
    make_sampler,
    truths_seed,
)
from app.core.model import Array, ModelSpec
from app.core.optimise import QueryOptimisation
from app.core.priors import DEFAULT_BOUND, PAPER_BOUND, BoundedUniformPrior
from app.core.stopping import StoppingRule
from app.core.users import canonical_truth, truth_with_mode_likelihood
from app.experiments import diagnose, report, runner, worlds

DEFAULT_SCREEN = f"{Screening().particles}:{Screening().candidates}"  # the study server's


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``simulate`` and ``summarize`` subcommands."""
    p = sub.add_parser("simulate", help="run simulated users through active learning")
    p.add_argument(
        "--world",
        choices=("random", "driving", "navigation"),
        default="random",
        help="random-feature queries (no dynamics), or the driving or navigation query database",
    )
    p.add_argument(
        "--database",
        type=Path,
        help="query database (.npz) for --world driving or navigation (default: "
        "data/queries-s2-n10000-seed0.npz, data/navigation-s2-n10000-seed0.npz)",
    )
    p.add_argument("--acquisition", choices=METHODS, default="information")
    p.add_argument(
        "--sampler",
        choices=SAMPLERS,
        default="smc",
        help="smc: resample-move SMC (default); mh: the paper's Metropolis-Hastings",
    )
    p.add_argument("--user", choices=("oracle", "noisy"), default="oracle")
    p.add_argument("--modes", "-k", type=int, default=2)
    p.add_argument("--subqueries", "-s", type=int, default=2)
    p.add_argument("--features", "-d", type=int, default=5)
    p.add_argument(
        "--transition-prior",
        default="uniform",
        help="uniform, identity, band, or a JSON k×k matrix",
    )
    p.add_argument(
        "--mode-bias",
        action="store_true",
        help="k >= 2: a constant feature in the mode utilities (b_j, uniform on [-3, 3]), so a "
        "user can prefer one mode whatever the trajectory (the paper's H3)",
    )
    p.add_argument(
        "--prior-bound",
        type=float,
        default=DEFAULT_BOUND,
        help=f"the prior's bound on every ||w_j|| and ||alpha_j|| (default {DEFAULT_BOUND:g}; "
        f"{PAPER_BOUND:g} = the value of runs before issue 15; docs/core.md, 'Prior bound')",
    )
    p.add_argument("--queries", type=int, default=100, help="queries per simulated user")
    p.add_argument("--database-size", type=int, default=10000, help="random-feature queries")
    p.add_argument("--truths", type=int, default=5, help="number of ground truths")
    p.add_argument("--truths-file", type=Path, help='JSON [{"w": [[...]], "alpha": [[...]]}, ...]')
    p.add_argument(
        "--mode-likelihood",
        type=float,
        help="k=2: draw truths whose mean p(m=M1) over the database is this (Fig. 4)",
    )
    p.add_argument(
        "--samples",
        type=int,
        default=None,
        help=f"posterior samples M (default: {worlds.DEFAULT_SAMPLES['driving']} in the driving "
        f"world, as a new study's, {worlds.DEFAULT_SAMPLES['random']} in random features)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--threads",
        type=int,
        default=2,
        help="threads for query selection (--workers 1; 1 per worker otherwise)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="run the truths in this many processes (default 1; same results, each truth is "
        "seeded by its index)",
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run the truths on a Dask distributed cluster, e.g. tcp://HOST:8786 (workers "
        "started with `dask worker ADDRESS`; docs/experiments/README.md)",
    )
    p.add_argument(
        "--scheduler-timeout",
        type=float,
        default=30.0,
        metavar="SECONDS",
        help="--scheduler: give up connecting after this long (default 30)",
    )
    p.add_argument(
        "--fresh",
        action="store_true",
        help="discard the finished truths in OUT/truths/ instead of resuming from them",
    )
    p.add_argument(
        "--screen",
        metavar="PARTICLES:CANDIDATES",
        default=DEFAULT_SCREEN,
        help="two-stage selection: screen every query on PARTICLES posterior draws, rescore "
        f"the best CANDIDATES on all samples (default {DEFAULT_SCREEN}, the study server's); "
        "0 = score every query on all samples",
    )
    p.add_argument(
        "--mode-jumps",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="smc: after every move stage, one MH step proposing a swap of two modes' w "
        "(k = 2: also the label swap reflected through the label order); on by default "
        "with --sampler smc, --no-mode-jumps for random-walk moves only (runs before "
        "issue 15's mode-jump default)",
    )
    p.add_argument(
        "--evidence",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="write log_evidence, log_bf_one_mode and log_bf_no_switch every iteration: an "
        "SMC of the one-mode and of the no-switching model advances beside the study's "
        "(about 2.5x the study sampler's update time, +70 %% wall time at k = 2, d = 5, "
        "M = 1000 with screened selection; docs/experiments/evidence.md); --no-evidence to skip",
    )
    p.add_argument(
        "--target",
        choices=TARGETS,
        default="all",
        help="information gain about every parameter (all, the paper's), about α only "
        "(alpha), about α once w's posterior variance is below --alpha-ratio × α's (auto), "
        "or about every parameter plus --naming-weight × about the naming of the modes once "
        "they are learned up to it and the posterior holds several namings (naming)",
    )
    p.add_argument(
        "--alpha-groups",
        type=int,
        default=8,
        help="--target alpha/auto: clusters of posterior samples by α (default 8)",
    )
    p.add_argument(
        "--alpha-ratio",
        type=float,
        default=0.5,
        help="--target auto: switch to α once w's mean posterior variance is below this "
        "times α's (default 0.5)",
    )
    p.add_argument(
        "--naming-weight",
        type=float,
        default=10.0,
        help="--target naming: the weight of I(answer; naming) added to I(answer; θ) (default 10)",
    )
    p.add_argument(
        "--naming-concentration",
        type=float,
        default=0.8,
        help="--target naming: aim at the naming once, with the samples renamed to one naming, "
        "every mode's ||E w_j|| / E||w_j|| is at least this (default 0.8)",
    )
    p.add_argument(
        "--stop-information",
        type=float,
        default=0.0,
        metavar="NATS",
        help="stop a truth's run once the best next query's score (its expected information "
        "in nats) is below this (default 0: off; docs/experiments/stopping.md)",
    )
    p.add_argument(
        "--stop-alpha-sd",
        type=float,
        default=0.0,
        metavar="SD",
        help="stop a truth's run once the posterior sd of every α component (in the reported "
        "naming) is below this (default 0: off)",
    )
    p.add_argument(
        "--min-queries",
        type=int,
        default=1,
        help="--stop-*: never stop before this many answered queries (default 1); --queries "
        "is the maximum",
    )
    p.add_argument(
        "--optimise",
        metavar="STARTS:PARTICLES:ITERATIONS",
        help="--world random, information gain: ask queries optimised beyond the database "
        "(every feature in [-1, 1], L-BFGS-B from the selection's STARTS best queries, on "
        "PARTICLES posterior draws, 0 = every sample; e.g. 3:256:50; default: the database)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=Path("results/simulate"),
        help="folder for results.csv, r.png, truths.png, config.json and posterior.npz; "
        "truths/ keeps every truth as it finishes, and the same command resumes from them",
    )
    p.add_argument(
        "--user-lapse",
        type=float,
        default=0.0,
        help="the simulated user answers a sub-query uniformly at random with this probability "
        "(default 0)",
    )
    p.add_argument(
        "--lapse",
        type=float,
        default=0.0,
        metavar="EPS",
        help="the model's lapse rate: P(answer) = (1 - EPS) p + EPS/n per sub-query (default 0, "
        "the paper's model)",
    )
    p.add_argument(
        "--weak-answers",
        action="store_true",
        help='offer "about the same" per sub-query (model and simulated user, threshold --delta)',
    )
    p.add_argument(
        "--delta",
        type=float,
        default=0.75,
        help="--weak-answers: the perception threshold δ, P(A) = σ(w·Δ − δ) (default 0.75: "
        "about a quarter of random-world sub-queries answered 'same', docs/core.md)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=simulate)

    q = sub.add_parser("summarize", help="tables and a comparison plot of several runs")
    q.add_argument(
        "runs",
        nargs="+",
        type=Path,
        help="result folders (or results.csv files), or one sweep folder (rdyn sweep) for a "
        "table and plot across its grid",
    )
    q.add_argument("--at", default="10,20,40,60,100", help="checkpoints (comma-separated)")
    q.add_argument("--plot", type=Path, help="write a comparison PNG here")
    q.add_argument("--title", default="")
    q.add_argument(
        "--curves", type=Path, help="write per-truth curves (thin; mean bold) to this PNG"
    )
    q.add_argument(
        "--exclude-unidentifiable",
        action="store_true",
        help="leave out truths that `rdyn diagnose` found unidentifiable (listed either way)",
    )
    q.add_argument(
        "--up-to-naming",
        action="store_true",
        help="tabulate r up to the naming of the modes (the rn_* columns: every sample takes one "
        "naming of its modes, the truth its best relabelling) instead of r",
    )
    q.add_argument(
        "--against",
        type=Path,
        help="also print each run's lead over this run (a result folder on the same truths), "
        "paired by truth, with its paired standard error",
    )
    q.set_defaults(func=summarize)
    diagnose.register(sub)


def load_truths(path: Path, spec: ModelSpec) -> list[Array]:
    """Read ground truths from JSON, check their shapes, and put them in label order."""
    try:
        items = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise SystemExit(f"cannot read ground truths from {path}: {exc}") from exc
    k, d = spec.modes, spec.features
    truths = []
    for i, item in enumerate(items if isinstance(items, list) else []):
        w = np.asarray(item.get("w"), dtype=float)
        alpha = np.asarray(item.get("alpha", np.zeros((0, d))), dtype=float).reshape(-1, d)
        if w.shape != (k, d) or alpha.shape != (k - 1, d):
            raise SystemExit(f"ground truth {i}: w must be {k}x{d} and alpha {k - 1}x{d}")
        bias = None
        if spec.mode_bias:
            bias = np.asarray(item.get("bias", np.zeros(k - 1)), dtype=float).reshape(-1)
            if bias.shape != (k - 1,):
                raise SystemExit(f"ground truth {i}: bias must have {k - 1} values")
        truths.append(canonical_truth(w, alpha, bias))
    if not truths:
        raise SystemExit(f"{path}: expected a non-empty JSON list of {{'w', 'alpha'}} objects")
    return truths


def _truths(args: argparse.Namespace, features: Array, spec: ModelSpec) -> list[Array]:
    """Ground truths from --truths-file, or drawn (N(0, 1); --mode-likelihood adjusts α)."""
    if args.truths_file:
        return load_truths(args.truths_file, spec)
    rng = np.random.default_rng(truths_seed(args.seed))
    if args.mode_likelihood is None:
        return ground_truths(spec, args.truths, rng)
    if spec.modes != 2 or not 0.0 < args.mode_likelihood < 1.0:
        raise SystemExit("--mode-likelihood needs --modes 2 and a value strictly between 0 and 1")
    trajectories = features[:, : 2**spec.subqueries - 1].reshape(-1, spec.features)
    try:
        return [
            truth_with_mode_likelihood(spec, trajectories, args.mode_likelihood, rng)
            for _ in range(args.truths)
        ]
    except ValueError as exc:
        raise SystemExit(str(exc)) from exc


def _parse_screen(text: str | None) -> Screening | None:
    """--screen PARTICLES:CANDIDATES; "0" for none."""
    if not text or text.strip() == "0":
        return None
    try:
        particles, candidates = (int(x) for x in text.split(":"))
        return Screening(particles, candidates)
    except ValueError as exc:
        raise SystemExit(
            f"--screen: expected PARTICLES:CANDIDATES, two positive integers, got {text!r}"
        ) from exc


def _parse_optimise(args: argparse.Namespace) -> QueryOptimisation | None:
    """--optimise STARTS:PARTICLES:ITERATIONS, refused where the world has no feature box."""
    if not args.optimise:
        return None
    if args.world != "random":
        raise SystemExit("--optimise needs --world random (a driving query is a rendered clip)")
    if args.acquisition != "information" or args.target != "all":
        raise SystemExit("--optimise needs --acquisition information and --target all")
    if args.weak_answers or args.lapse:
        raise SystemExit("--optimise needs the binary answer model (no --weak-answers, no --lapse)")
    try:
        starts, particles, iterations = (int(x) for x in args.optimise.split(":"))
        return QueryOptimisation(starts, particles or None, iterations)
    except ValueError as exc:
        raise SystemExit(
            "--optimise: expected STARTS:PARTICLES:ITERATIONS, integers (STARTS, ITERATIONS "
            f">= 1, PARTICLES >= 0), got {args.optimise!r}"
        ) from exc


def simulate(args: argparse.Namespace) -> int:
    """Run the experiment, then write results.csv, r.png and config.json into --out."""
    if not (np.isfinite(args.prior_bound) and args.prior_bound > 0):
        raise SystemExit(f"--prior-bound must be a positive number, got {args.prior_bound}")
    if args.workers < 1:
        raise SystemExit(f"--workers must be >= 1, got {args.workers}")
    if args.scheduler and args.workers != 1:
        raise SystemExit("--workers and --scheduler: the cluster's workers run the truths")
    if not (np.isfinite(args.scheduler_timeout) and args.scheduler_timeout > 0):
        raise SystemExit(f"--scheduler-timeout must be > 0 seconds, got {args.scheduler_timeout}")
    optimise = _parse_optimise(args)  # refused before the world is loaded
    if args.samples is None:
        args.samples = worlds.DEFAULT_SAMPLES[args.world]
    try:
        features, spec, info = worlds.load_world(args)
    except ValueError as exc:
        raise SystemExit(str(exc)) from exc
    try:
        spec = spec.with_answer_model(args.lapse, args.delta if args.weak_answers else None)
        if not 0.0 <= args.user_lapse <= 1.0:
            raise ValueError(f"--user-lapse must be in [0, 1], got {args.user_lapse}")
    except ValueError as exc:
        raise SystemExit(f"--lapse/--weak-answers/--delta/--user-lapse: {exc}") from exc
    truths = _truths(args, features, spec)
    n_truths = len(truths)
    if args.mode_jumps and args.sampler != "smc":
        raise SystemExit("--mode-jumps needs --sampler smc")
    if args.mode_jumps is None:  # the default: on for the SMC, the MH has no such move
        args.mode_jumps = args.sampler == "smc"
    try:
        targeting = AlphaTargeting(
            args.target,
            args.alpha_groups,
            args.alpha_ratio,
            args.naming_weight,
            args.naming_concentration,
        )
    except ValueError as exc:
        raise SystemExit(f"--target/--alpha-groups/--naming-*: {exc}") from exc
    try:
        stopping = StoppingRule(args.stop_information, args.stop_alpha_sd, args.min_queries)
    except ValueError as exc:
        raise SystemExit(f"--stop-information/--stop-alpha-sd/--min-queries: {exc}") from exc
    if args.stop_information and args.acquisition != "information":
        raise SystemExit(
            "--stop-information needs --acquisition information (it is about information gain)"
        )
    screen = _parse_screen(args.screen)
    args.screen = f"{screen.particles}:{screen.candidates}" if screen else "0"
    config = ExperimentConfig(
        acquisition=args.acquisition,
        sampler=args.sampler,
        user=args.user,
        queries=args.queries,
        truths=n_truths,
        samples=args.samples,
        seed=args.seed,
        threads=args.threads,
        screen=screen,
        sampler_options={"mode_jumps": True} if args.mode_jumps else {},
        targeting=targeting,
        prior_bound=args.prior_bound,
        evidence=args.evidence,
        stopping=stopping if stopping.active else None,
        optimise=optimise,
        user_lapse=args.user_lapse,
    )
    _check_samplers(args, spec, config)
    start = time.perf_counter()
    job = runner.Job(spec, config)
    finger = runner.fingerprint(
        args, {"database": info["database"], "ground truths": runner.truths_digest(truths)}
    )
    store = runner.TruthStore(args.out, n_truths)
    store.check(finger, args.fresh)  # before connecting: a refusal changes nothing
    with runner.Executor(
        features, job, args.workers, args.scheduler, args.scheduler_timeout
    ) as executor:
        finished = set(store.open(finger, args.fresh))
        if finished:
            print(
                f"resuming: {len(finished)} of {n_truths} truths already finished", file=sys.stderr
            )
        todo = [(i, truth) for i, truth in enumerate(truths) if i not in finished]
        progress = None if args.quiet else runner.Progress(n_truths, len(finished), args.queries)
        interrupted = False
        try:
            with runner.interrupts():
                executor.run(todo, store.write, progress)
        except KeyboardInterrupt:
            interrupted = True
        if progress:
            progress.close()
    with runner.deferred_interrupts() as came:
        done = store.finished()
        if done:
            _write_results(args, spec, info, truths, store, done, start, interrupted)
    if interrupted or came:
        print(
            f"interrupted: {len(done)} of {n_truths} truths finished; run the same command "
            "again to finish",
            file=sys.stderr,
        )
        return 130
    return 0


def _check_samplers(args: argparse.Namespace, spec: ModelSpec, config: ExperimentConfig) -> None:
    """Build the run's samplers once here, so that --samples they refuse is a clear error
    before anything runs (not a traceback from every worker)."""
    if args.samples < 1:
        raise SystemExit(f"--samples must be >= 1, got {args.samples}")
    prior = BoundedUniformPrior(spec, bound=args.prior_bound)
    rng = np.random.default_rng(0)
    try:
        make_sampler(args.sampler, prior, args.samples, rng, **config.sampler_options)
        if args.evidence:  # the alternatives' samplers are SMCs of as many particles
            make_sampler("smc", prior, args.samples, rng)
    except ValueError as exc:
        raise SystemExit(f"--samples {args.samples} with --sampler {args.sampler}: {exc}") from exc


def _write_results(
    args: argparse.Namespace,
    spec: ModelSpec,
    info: dict,
    truths: list[Array],
    store: runner.TruthStore,
    done: list[int],
    start: float,
    interrupted: bool,
) -> None:
    """results.csv, posterior.npz, r.png, truths.png and config.json of the finished truths,
    and the summary table on stdout."""
    rows = [row for i in done for row in store.rows(i)]
    n_truths = len(truths)
    extra = {
        "world": args.world,
        "acquisition": args.acquisition,
        "sampler": args.sampler,
        "user": args.user,
        "modes": spec.modes,
        "subqueries": spec.subqueries,
        "features": spec.features,
        "samples": args.samples,
        "seed": args.seed,
        "mode_likelihood": "" if args.mode_likelihood is None else args.mode_likelihood,
        "screen": args.screen,  # what was used, "0" for none
        "mode_bias": int(spec.mode_bias),
        "mode_jumps": int(args.mode_jumps),
        "alpha_target": args.target,
        "alpha_groups": args.alpha_groups,
        "alpha_ratio": args.alpha_ratio,
        "naming_weight": args.naming_weight,
        "naming_concentration": args.naming_concentration,
        "prior_bound": args.prior_bound,
        "evidence": int(args.evidence),
        "stop_information": args.stop_information,
        "stop_alpha_sd": args.stop_alpha_sd,
        "min_queries": args.min_queries,
        "optimise": args.optimise or "",
        "user_lapse": args.user_lapse,
        "lapse": spec.lapse,
        "weak_threshold": "" if spec.weak_threshold is None else spec.weak_threshold,
    }
    out: Path = args.out
    runner.write_atomic(out / "results.csv", lambda p: report.write_csv(p, rows, extra))
    runner.write_posteriors(out / "posterior.npz", truths, store, done)
    title = (
        f"{args.world} world, {args.acquisition} + {args.sampler}, {args.user} users, "
        f"k={spec.modes} s={spec.subqueries} d={spec.features}, {n_truths} truths"
    )
    runner.write_atomic(out / "r.png", lambda p: report.plot_r(rows, p, title))
    curves = {out.name: rows}
    runner.write_atomic(out / "truths.png", lambda p: report.plot_truth_curves(curves, p, title))
    meta = {
        **extra,
        **info,
        "queries": args.queries,
        "truths": n_truths,
        "transition_prior": spec.G.tolist(),
        "transition_prior_arg": args.transition_prior,
        "database_size": args.database_size,
        "database_path": "" if args.database is None else str(args.database),
        "seconds": time.perf_counter() - start,
    }
    if interrupted:
        meta["finished_truths"] = len(done)
    runner.write_atomic(out / "config.json", lambda p: p.write_text(json.dumps(meta, indent=2)))
    print(report.summary_table({out.name: rows}, _checkpoints(args.queries)))
    if args.stop_information > 0 or args.stop_alpha_sd > 0:  # StoppingRule.active
        print()
        print(stopping_summary(rows))
    print(f"wrote {out / 'results.csv'}, {out / 'r.png'}, {out / 'config.json'}")


def stopping_summary(rows: list[dict]) -> str:
    """Queries used and r at the stop (each truth's last row), mean ± SE and the worst
    truth, and why the runs stopped."""
    last: dict[int, dict] = {}
    for row in rows:
        if row["truth"] not in last or row["iteration"] > last[row["truth"]]["iteration"]:
            last[row["truth"]] = row
    ends = [last[t] for t in sorted(last)]

    def stat(values: list[float]) -> str:
        v = np.asarray(values, dtype=float)
        se = v.std(ddof=1) / np.sqrt(v.size) if v.size > 1 else 0.0
        return f"{v.mean():.2f} ± {se:.2f}"

    used = [e["iteration"] for e in ends]
    lines = [f"queries used: {stat(used)} (most {max(used)}, fewest {min(used)})"]
    for key in sorted(k for k in ends[0] if k.startswith(("r_", "rn_"))):
        worst = min(ends, key=lambda e: e[key])
        at = stat([e[key] for e in ends])
        lines.append(f"{key} at stop: {at} (worst {worst[key]:.2f}, #{worst['truth']})")
    reasons = [e.get("stop") or "max" for e in ends]
    lines.append(
        "stopped by: " + ", ".join(f"{r} {reasons.count(r)}" for r in sorted(set(reasons)))
    )
    return "\n".join(lines)


def _checkpoints(queries: int) -> list[int]:
    return [c for c in (10, 20, 40, 60, 100) if c <= queries] or [queries]


def summarize(args: argparse.Namespace) -> int:
    """Print a Markdown table of several runs and optionally plot them together."""
    from app.experiments import sweep_report  # a sweep folder: its cells across the grid

    if len(args.runs) == 1 and sweep_report.is_sweep(args.runs[0]):
        return _summarize_sweep(args.runs[0], args)
    args.runs = sweep_report.expand(args.runs)  # a sweep among runs: its finished cells
    runs = {}
    named = getattr(args, "up_to_naming", False)  # r up to the naming of the modes
    against = [args.against] if args.against else []
    names = run_names([_results_csv(p) for p in [*args.runs, *against]])
    for path in args.runs:
        csv_path = _results_csv(path)
        name = names[csv_path.resolve()]
        if name in runs:
            raise SystemExit(f"{csv_path} is given twice")
        runs[name] = report.read_csv(csv_path)
        if named:
            runs[name] = _up_to_naming(runs[name], csv_path)
    notes = _diagnosis_notes(args.runs, runs, args.exclude_unidentifiable, names)
    checkpoints = [int(c) for c in args.at.split(",") if c.strip()]
    baseline = _baseline(args.against, args.runs, names) if args.against else None
    if baseline and named:
        baseline = (baseline[0], _up_to_naming(baseline[1], args.against))
    print(report.summary_table(runs, checkpoints))
    if baseline:
        others = {n: rows for n, rows in runs.items() if n != baseline[0]}
        print()
        print(report.lead_table(others or runs, baseline, checkpoints))
    print()
    print(report.wall_time_table(runs))
    if notes:
        print()
        print("\n".join(notes))
    if args.plot:
        report.plot_comparison(runs, args.plot, args.title)
        print(f"wrote {args.plot}")
    if args.curves:
        ylabel = "r up to naming" if named else "r (eq. 12)"
        report.plot_truth_curves(runs, args.curves, args.title, ylabel)
        print(f"wrote {args.curves}")
    return 0


def _summarize_sweep(folder: Path, args: argparse.Namespace) -> int:
    """`rdyn summarize DIR` on a sweep folder: the table across the grid, DIR/summary.csv and,
    with --plot, the figure (app/experiments/sweep_report.py)."""
    from app.experiments import sweep_report

    if args.against:
        raise SystemExit("--against pairs runs by truth: give cell folders, not a sweep folder")
    record, runs, status = sweep_report.finished_runs(folder)
    if args.up_to_naming:
        runs = {n: _up_to_naming(rows, folder / n / "results.csv") for n, rows in runs.items()}
    names = {(folder / n / "results.csv").resolve(): n for n in runs}
    notes = _diagnosis_notes([folder / n for n in runs], runs, args.exclude_unidentifiable, names)
    checkpoints = [int(c) for c in args.at.split(",") if c.strip()]
    print(sweep_report.grid_table(record, runs, status, checkpoints))
    if runs:
        print()
        print(report.wall_time_table(runs))
    if notes:
        print()
        print("\n".join(notes))
    rows = sweep_report.summary_rows(record, runs, status, checkpoints)
    sweep_report.write_summary_csv(folder / "summary.csv", rows)
    print(f"wrote {folder / 'summary.csv'}")
    if (args.plot or args.curves) and not runs:
        raise SystemExit(f"{folder}: no finished cells to plot")
    if args.plot:
        title = args.title or f"sweep {folder.resolve().name}: mean r ± SE across truths"
        sweep_report.plot_grid(record, runs, args.plot, title)
        print(f"wrote {args.plot}")
    if args.curves:
        ylabel = "r up to naming" if args.up_to_naming else "r (eq. 12)"
        report.plot_truth_curves(runs, args.curves, args.title, ylabel)
        print(f"wrote {args.curves}")
    return 0


def _up_to_naming(rows: list[dict], source: Path) -> list[dict]:
    """Rows whose r_* columns hold r up to naming (the rn_* columns)."""
    if not rows or not any(k.startswith("rn_") for k in rows[0]):
        raise SystemExit(f"{source} has no r up to naming (rn_* columns): rerun the simulation")
    out = []
    for row in rows:
        kept = {k: v for k, v in row.items() if not k.startswith(("r_", "rn_"))}
        out.append({**kept, **{"r_" + k[3:]: v for k, v in row.items() if k.startswith("rn_")}})
    return out


def _results_csv(path: Path) -> Path:
    csv_path = path / "results.csv" if path.is_dir() else path
    if csv_path.suffix != ".csv" or not csv_path.exists():
        raise SystemExit(f"no results CSV at {csv_path}")
    return csv_path


def run_names(csvs: list[Path]) -> dict[Path, str]:
    """A name per run for the tables, keyed by its results CSV's resolved path: the run's
    folder name as given (a symlink keeps its own name), the CSV's file name added where two
    CSVs share a folder, and as many of the last path parts as tell runs apart where two have
    the same name (``a/ig`` and ``b/ig``)."""
    shown: dict[Path, tuple[str, ...]] = {}
    for csv_path in csvs:
        key = csv_path.resolve()
        if key not in shown:
            shown[key] = Path(os.path.abspath(csv_path)).parts
    folders = [parts[:-1] for parts in shown.values()]
    shared = {key: folders.count(parts[:-1]) > 1 for key, parts in shown.items()}
    parts_of = {key: parts if shared[key] else parts[:-1] for key, parts in shown.items()}
    names: dict[Path, str] = {}
    for key, parts in parts_of.items():
        for depth in range(2 if shared[key] else 1, len(parts) + 1):  # folder/file at least
            name = "/".join(parts[-depth:])
            others = ("/".join(p[-depth:]) for k, p in parts_of.items() if k != key)
            if name not in others:
                break
        names[key] = name
    return names


def _baseline(path: Path, runs: list[Path], names: dict[Path, str]) -> tuple[str, list[dict]]:
    """The ``--against`` run, refused unless every run has the same ground truths as it (the
    truths in posterior.npz where both runs kept them, else the same seed and truth count)."""
    base_csv = _results_csv(path)
    base_truths = _run_truths(base_csv.parent)
    for run in runs:
        folder = _results_csv(run).parent
        truths = _run_truths(folder)
        if base_truths[0] is not None and truths[0] is not None:
            same = base_truths[0].shape == truths[0].shape and np.array_equal(
                base_truths[0], truths[0]
            )
        else:
            same = base_truths[1] == truths[1]
        if not same:
            raise SystemExit(
                f"--against: {folder} and {base_csv.parent} were not run on the same truths; "
                "a paired lead needs runs on the same truths (the same seed and truth count)"
            )
    return names[base_csv.resolve()], report.read_csv(base_csv)


def _run_truths(folder: Path) -> tuple[Array | None, tuple | None]:
    """A run's truths (posterior.npz) if kept, and (seed, truths) from config.json."""
    truths = None
    if (folder / "posterior.npz").exists():
        with np.load(folder / "posterior.npz") as post:
            truths = post["truths"]
    key = None
    if (folder / "config.json").exists():
        config = json.loads((folder / "config.json").read_text())
        key = (config.get("seed"), config.get("truths"))
    return truths, key


def _diagnosis_notes(
    paths: list[Path], runs: dict[str, list[dict]], exclude: bool, names: dict[Path, str]
) -> list[str]:
    """One line per run with a diagnosis.json (from ``rdyn diagnose``) naming the diagnosed
    truths and their verdicts; with ``exclude``, unidentifiable truths' rows are dropped."""
    notes = []
    for path in paths:
        folder = path if path.is_dir() else path.parent
        diag = folder / "diagnosis.json"
        if not diag.exists():
            continue
        name = names[_results_csv(path).resolve()]
        records = json.loads(diag.read_text())
        bad = {rec["truth"] for rec in records if rec["verdict"] == "unidentifiable"}
        listed = ", ".join(f"#{rec['truth']} {rec['verdict']}" for rec in records) or "none"
        note = f"- {name}: diagnosed truths (rdyn diagnose): {listed}"
        if exclude and bad:
            runs[name] = [r for r in runs[name] if int(r["truth"]) not in bad]
            note += f"; {len(bad)} unidentifiable left out of the tables"
        notes.append(note)
    return notes
