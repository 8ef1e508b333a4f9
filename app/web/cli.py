"""`rdyn db upgrade|downgrade`, `rdyn demo`, `rdyn dry-run`, `rdyn serve`: run the study server."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from app.web.settings import Settings


def register(sub: argparse._SubParsersAction) -> None:
    """Add the server's subcommands to the `rdyn` parser."""
    db = sub.add_parser("db", help="migrate the study database (DATABASE_URL)")
    db_sub = db.add_subparsers(dest="db_command", required=True)
    up = db_sub.add_parser("upgrade", help="migrate up (default: to the newest revision)")
    up.add_argument("revision", nargs="?", default="head")
    up.set_defaults(func=run_db, direction="upgrade")
    down = db_sub.add_parser("downgrade", help="migrate down (default: drop every table)")
    down.add_argument("revision", nargs="?", default="base")
    down.set_defaults(func=run_db, direction="downgrade")

    demo = sub.add_parser("demo", help="create a ready study (idempotent) and print its link")
    demo.add_argument("--slug", default="demo")
    demo.add_argument("--name", default=None, help="default: the world's, e.g. "
                      "'Driving preferences (demo)'")  # fmt: skip
    demo.add_argument("--queries", type=int, default=10, help="hierarchical queries N")
    demo.add_argument("--ratings", type=int, default=3, help="validation rating items")
    demo.add_argument("--samples", type=int, default=2000, help="posterior samples M")
    demo.add_argument("--acquisition", default="information", help="information, volume, random")
    demo.add_argument("--query-db", default=None, help="query database (.npz); built if missing")
    demo.add_argument("--redirect-url", default=None, help="completion URL; {code} is filled in")
    demo.add_argument("--completion-code", default=None, help="study-wide completion code")
    demo.set_defaults(func=run_demo)

    dry = sub.add_parser("dry-run", help="run simulated participants through a study's HTTP flow")
    dry.add_argument("--study", required=True, help="study slug")
    dry.add_argument("--n", type=int, default=10, help="simulated participants")
    dry.add_argument("--user", choices=("oracle", "noisy"), default="oracle")
    dry.add_argument("--queries", type=int, default=None, help="stop after Q queries (default N)")
    dry.add_argument("--base-url", default=None, help="a running server; default: in-process")
    dry.add_argument("--truths-file", default=None, help="JSON list of ground truths (P values)")
    dry.add_argument("--plot", default=None, help="write the r plot (PNG) here")
    dry.add_argument("--seed", type=int, default=0, help="seed of the truths and the users")
    dry.set_defaults(func=run_dry_run)

    serve = sub.add_parser("serve", help="serve the study (uvicorn)")
    serve.add_argument("--host", default="127.0.0.1")
    serve.add_argument("--port", type=int, default=8000)
    serve.add_argument("--workers", type=int, default=1, help="uvicorn worker processes")
    serve.set_defaults(func=run_serve)

    from app.web import backup_cli  # `rdyn backup`, `rdyn restore`

    backup_cli.register(sub)


def run_db(args: argparse.Namespace) -> int:
    """Run the migrations up or down."""
    from app.study import migrate

    url = Settings.from_env().database_url
    getattr(migrate, args.direction)(url, args.revision)
    print(f"database {url}: {args.direction} to {args.revision} done")
    return 0


def ensure_query_db(path: Path) -> str:
    """Build the default query database (n=10000, seed 0) at ``path`` if missing; its checksum."""
    from app.driving.querydb import build_query_database
    from app.worlds.registry import load_query_database

    if not path.exists():
        print(f"building the query database {path} (n=10000, seed 0) ...", flush=True)
        t0 = time.perf_counter()
        path.parent.mkdir(parents=True, exist_ok=True)
        build_query_database(10000, 2, 0).save(path)
        print(f"built in {time.perf_counter() - t0:.1f} s")
    return load_query_database(path).checksum


def demo_name(path: Path) -> str:
    """The demo study's name in the words of the database's world: "Driving preferences
    (demo)" for driving, else "<world title> (demo)" (its public title is the world's:
    ``admin.create_study``); ``ValueError`` if the file is not a query database."""
    from app.worlds.registry import load_query_database, world_block

    block = world_block(load_query_database(path))
    if block["name"] == "driving":
        return "Driving preferences (demo)"
    return f"{block['title']} (demo)"


def admin_token(settings: Settings | None = None) -> str:
    """RDYN_ADMIN_TOKEN, else the token in data/admin_token (generated on first use)."""
    from app.web.auth import ensure_admin_token

    return ensure_admin_token(settings or Settings.from_env())


def run_demo(args: argparse.Namespace) -> int:
    """Create the demo study unless it exists (open, through the API's checks:
    ``admin.create_study``); print the participant link and admin token."""
    from app.study import studies
    from app.study.db import make_engine, make_sessionmaker, transaction
    from app.study.errors import StudyError
    from app.study.learning.runtime import LearningRuntime
    from app.study.research import admin
    from app.web.security import query_db_policy

    settings = Settings.from_env()
    path = Path(args.query_db or settings.query_db)
    ensure_query_db(path)
    try:
        name = args.name or demo_name(path)
    except ValueError as exc:
        print(f"cannot create study {args.slug!r}: query_db: {exc}")
        return 2
    config = {
        "n_queries": args.queries,
        "n_ratings": args.ratings,
        "samples": args.samples,
        "acquisition": args.acquisition,
        "query_db": str(path.resolve()),
        "redirect_url": args.redirect_url,
        "completion_code": args.completion_code,
    }
    engine = make_engine(settings.database_url)
    resources = LearningRuntime(query_db_policy=query_db_policy(settings))
    try:
        with transaction(make_sessionmaker(engine)) as session:
            if studies.get(session=session, slug=args.slug) is None:
                admin.create_study(
                    session=session,
                    slug=args.slug,
                    name=name,
                    config=config,
                    resources=resources,
                    open_now=True,
                )
                print(f"created study {args.slug!r}")
            else:
                print(f"study {args.slug!r} exists (unchanged)")
    except StudyError as exc:
        print(f"cannot create study {args.slug!r}: {exc.detail}")
        return 2
    finally:
        resources.close()
        engine.dispose()
    print(f"participant link: http://127.0.0.1:8000/s/{args.slug}")
    print(f"admin token: {admin_token(settings)}")
    return 0


def run_dry_run(args: argparse.Namespace) -> int:
    """Run a dry run against --base-url or the configured database in-process; print r."""
    import json

    import httpx
    import numpy as np

    from app.web.dryrun import simulate
    from app.web.dryrun.client import ApiError, in_process_client
    from app.web.dryrun.report import summary

    settings = Settings.from_env()
    try:
        truths = json.loads(Path(args.truths_file).read_text()) if args.truths_file else None
    except (OSError, ValueError) as exc:
        print(f"rdyn dry-run: cannot read --truths-file: {exc}")
        return 2
    options = dict(
        slug=args.study,
        admin_token=admin_token(settings),
        n=args.n,
        user=args.user,
        queries=args.queries,
        truths=truths,
        rng=np.random.default_rng(args.seed),
        progress=lambda k: print(f"participant {k}/{args.n} done", flush=True),
    )
    try:
        if args.base_url:
            with httpx.Client(base_url=args.base_url, timeout=120) as client:
                report = simulate.run_dry_run(client, **options)
        else:
            from app.web.app import create_app

            with in_process_client(create_app(settings), lifespan=True) as client:
                report = simulate.run_dry_run(client, **options)
    except (ApiError, ValueError) as exc:  # bad input: a message, not a traceback
        print(f"rdyn dry-run: {exc}")
        return 2
    print(summary(report))
    if args.plot:
        from app.experiments.report import plot_r

        title = f"dry run {args.study}: {args.n} {args.user} participants"
        plot_r(report.rows, Path(args.plot), title)
        print(f"plot: {args.plot}")
    return 0


def run_serve(args: argparse.Namespace) -> int:
    """Serve ``create_app(Settings.from_env())`` with uvicorn."""
    import uvicorn

    from app.study import storage

    settings = Settings.from_env()  # fail early on a bad setting
    problem = storage.startup_problem(settings.database_url)
    try:
        token = None if problem else admin_token(settings)
    except OSError as exc:  # e.g. data/admin_token in a read-only folder
        where = settings.admin_token_file
        problem = f"cannot write the admin token file {where}: {storage.os_reason(exc, where)}"
    if problem:  # one line, not a traceback; nothing is served
        print(f"rdyn serve: cannot start: {problem}", file=sys.stderr, flush=True)
        return 2
    print(f"admin token: {token}", flush=True)
    uvicorn.run(
        "app.web.cli:app_from_env",
        factory=True,
        host=args.host,
        port=args.port,
        workers=args.workers,
        # Trust X-Forwarded-* only from the proxies the settings name (none by default).
        proxy_headers=bool(settings.forwarded_allow_ips),
        forwarded_allow_ips=settings.forwarded_allow_ips or None,
    )
    return 0


def app_from_env():  # noqa: ANN201
    """The app of the environment's settings (uvicorn factory)."""
    from app.web.app import create_app

    return create_app(Settings.from_env())
