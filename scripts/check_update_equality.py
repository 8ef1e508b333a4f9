"""Check that this checkout's SMC update is bit for bit the old code's (not a test).

Runs the same cases in two checkouts, each in its own subprocess (``--emit``), and compares
every array with ``np.array_equal``: the particles, log-weights, log-likelihoods, per-population
log evidence, scale and RNG state after every update, the posterior's weights and its
diagnostics. The cases cover a random world (random features, s = 1, 2, 3) and the driving
query database (s = 2, through ``posterior.recompute``/``advance`` and the snapshot
round-trip, as the study server runs it), k = 1, 2, 3, the transition priors uniform (the
factorised likelihoods), band (the forward recursion) and identity (the static mixture), the
lapse and weak answer models, the mode bias, a Gaussian prior, mode jumps on and off, 1-80
answers fed one at a time or in chunks, and several seeds.

    /work/main/.venv/bin/python scripts/check_update_equality.py --base /work/wt-base

Exit status 0 when every array agrees; 1 (listing the first differences) otherwise.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
QUERY_DB = "data/queries-s2-n10000-seed0.npz"


def cases() -> list[dict]:
    """The cases: a name and its settings."""
    out = []
    for k in (1, 2, 3):
        for s in (1, 2, 3):
            for G in ("uniform", "band", "identity"):
                if k == 1 and G != "uniform":
                    continue
                for answers in ("plain", "lapse", "weak", "weak+lapse"):
                    for jumps in (False, True):
                        if jumps and k == 1:
                            continue
                        seed = 10 * k + s + len(out)
                        n = (1, 7, 25, 80)[len(out) % 4]
                        out.append(dict(world="random", k=k, s=s, G=G, answers=answers,
                                        jumps=jumps, seed=seed, n=n, M=200, bias=False,
                                        prior="uniform", chunk=1 + len(out) % 3))  # fmt: skip
    for k in (2, 3):
        out.append(dict(world="random", k=k, s=2, G="uniform", answers="plain", jumps=True,
                        seed=k, n=30, M=200, bias=True, prior="uniform", chunk=1))  # fmt: skip
        out.append(dict(world="random", k=k, s=2, G="band", answers="lapse", jumps=False,
                        seed=k + 5, n=20, M=200, bias=False, prior="gaussian",
                        chunk=2))  # fmt: skip
    for k in (1, 2, 3):
        for answers in ("plain", "weak+lapse"):
            for jumps in (False, True):
                for seed in (1, 2):
                    if jumps and k == 1:
                        continue
                    out.append(dict(world="driving", k=k, s=2, G="uniform", answers=answers,
                                    jumps=jumps, seed=seed + 100 * k, n=(12, 50)[seed - 1],
                                    M=1000, bias=False, prior="uniform", chunk=1))  # fmt: skip
    out.append(dict(world="driving", k=2, s=2, G="band", answers="plain", jumps=True,
                    seed=9, n=20, M=1000, bias=False, prior="uniform", chunk=1))  # fmt: skip
    return out


def _spec(case: dict):  # noqa: ANN202 - imported from the checkout under test
    from app.core.model import ModelSpec, transition_prior

    G = transition_prior(case["G"], case["k"])
    lapse = 0.05 if "lapse" in case["answers"] else 0.0
    weak = 0.3 if "weak" in case["answers"] else None
    return ModelSpec.create(case["k"], 5, case["s"], G, mode_bias=case["bias"], lapse=lapse,
                            weak_threshold=weak)  # fmt: skip


def _prior(spec, case: dict):  # noqa: ANN001, ANN202
    from app.core.priors import BoundedUniformPrior, GaussianPrior

    if case["prior"] == "uniform":
        return BoundedUniformPrior(spec)
    rng = np.random.default_rng(case["seed"] + 1000)
    mean = 0.1 * rng.standard_normal(spec.n_params)
    mean[(spec.modes) * spec.features :: spec.features][: spec.modes - 1] = np.linspace(
        0.6, 0.2, spec.modes - 1
    )
    return GaussianPrior(spec, mean, 0.03 * np.eye(spec.n_params))


def _record(out: dict, key: str, smc, posterior) -> None:  # noqa: ANN001
    state = smc.get_state()
    for name in ("particles", "log_w", "loglik"):
        out[f"{key}/{name}"] = state[name]
    out[f"{key}/log_z"] = np.array([]) if state["log_z"] is None else state["log_z"]
    out[f"{key}/scale"] = np.array(state["scale"])
    rng = state["rng"]["state"]
    out[f"{key}/rng"] = np.array([rng["state"], rng["inc"]], dtype=object).astype(str)
    out[f"{key}/weights"] = posterior.weights
    out[f"{key}/samples"] = posterior.samples
    diag = posterior.diagnostics.as_dict()
    diag.pop("seconds", None)
    out[f"{key}/diagnostics"] = np.array(repr(sorted(diag.items())))


def _random_case(case: dict, out: dict, key: str) -> None:
    from app.core.likelihood import AnswerData
    from app.core.samplers import SequentialMonteCarlo

    spec = _spec(case)
    rng = np.random.default_rng(case["seed"])
    features = rng.standard_normal((case["n"], spec.n_nodes, spec.features))
    answers = rng.integers(spec.n_codes, size=(case["n"], spec.subqueries))
    data = AnswerData(spec).append(features, answers)
    prior = _prior(spec, case)
    smc = SequentialMonteCarlo(prior, n_particles=case["M"], mode_jumps=case["jumps"],
                               rng=np.random.default_rng(case["seed"] + 1))  # fmt: skip
    seen, step = 0, 0
    while seen < case["n"]:
        seen = min(case["n"], seen + case["chunk"])
        if step % 2:  # the round trip through the stored state, every other update
            smc = SequentialMonteCarlo.from_state(prior, smc.get_state(), mode_jumps=case["jumps"])
        posterior = smc.update(data.subset(slice(0, seen)))
        _record(out, f"{key}/{seen}", smc, posterior)
        step += 1
    if case["k"] > 1 and seen:
        posterior = smc.rejuvenate(data)
        _record(out, f"{key}/rejuvenate", smc, posterior)
        out[f"{key}/jumped"] = np.array(smc.jump(data))
        _record(out, f"{key}/jump", smc, smc.posterior())


def _driving_case(case: dict, out: dict, key: str, db) -> None:  # noqa: ANN001
    from app.study.learning import posterior as post
    from app.study.learning import snapshots

    spec = _spec(case)
    rng = np.random.default_rng(case["seed"])
    queries = rng.choice(len(db), case["n"], replace=False)
    choices = "ABS" if spec.weak else "AB"
    answered = []
    for q in queries:
        picked = [choices[int(i)] for i in rng.integers(len(choices), size=spec.subqueries)]
        continued = [c if c != "S" else "AB"[int(rng.integers(2))] for c in picked]
        answered.append(post.AnsweredQuery(int(q), picked, continued))
    prior = _prior(spec, case)
    smc, posterior = post.recompute(spec, db, case["seed"], case["M"], answered[:1], prior,
                                    mode_jumps=case["jumps"])  # fmt: skip
    row = snapshots.encode(smc, posterior, 1)
    for n in range(2, case["n"] + 1):
        state = snapshots.decode_state(row)
        smc, posterior = post.advance(spec, db, state, answered[:n], prior,
                                      mode_jumps=case["jumps"])  # fmt: skip
        row = snapshots.encode(smc, posterior, n)
        if n in (2, 10, 25, case["n"]):
            _record(out, f"{key}/{n}", smc, posterior)
            out[f"{key}/{n}/row-samples"] = np.frombuffer(row.samples, dtype=np.uint8)
            out[f"{key}/{n}/row-weights"] = np.frombuffer(row.weights, dtype=np.uint8)
            out[f"{key}/{n}/row-state"] = np.array(repr(sorted(row.state.items())))
            arrays = snapshots.decode_state(row)
            for name in ("particles", "log_w", "loglik", "log_z"):
                out[f"{key}/{n}/row-{name}"] = arrays[name]
    smc, posterior = post.recompute(spec, db, case["seed"], case["M"], answered, prior,
                                    mode_jumps=case["jumps"])  # fmt: skip
    _record(out, f"{key}/recompute", smc, posterior)


def emit(path: str, only: int | None) -> None:
    """Run every case in the checkout on PYTHONPATH and save the arrays to ``path``."""
    from app.driving.querydb import QueryDatabase

    db = QueryDatabase.load(ROOT / QUERY_DB)
    out: dict = {}
    for i, case in enumerate(cases()):
        if only is not None and i >= only:
            break
        key = f"case{i}"
        if case["world"] == "random":
            _random_case(case, out, key)
        else:
            _driving_case(case, out, key, db)
    np.savez(path, **out)


def run(checkout: Path, path: str, only: int | None) -> None:
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--emit", path]
    if only is not None:
        cmd += ["--cases", str(only)]
    subprocess.run(cmd, check=True, env=env, cwd=checkout)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--base", type=Path, default=Path("/work/wt-base"), help="the old checkout")
    p.add_argument("--new", type=Path, default=ROOT, help="the checkout under test")
    p.add_argument("--cases", type=int, default=None, help="only the first N cases")
    p.add_argument("--emit", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.emit:
        emit(args.emit, args.cases)
        return 0
    with tempfile.TemporaryDirectory(prefix="rdyn-eq-") as tmp:
        old, new = f"{tmp}/old.npz", f"{tmp}/new.npz"
        run(args.base, old, args.cases)
        run(args.new, new, args.cases)
        with np.load(old) as a, np.load(new) as b:
            keys_a, keys_b = set(a.files), set(b.files)
            bad = sorted(keys_a ^ keys_b)
            bad += [key for key in sorted(keys_a & keys_b) if not _equal(a[key], b[key])]
            n = len(keys_a | keys_b)
    n_cases = len(cases()) if args.cases is None else min(args.cases, len(cases()))
    if bad:
        print(f"{len(bad)} of {n} arrays differ ({n_cases} cases), e.g.:")
        for key in bad[:20]:
            print(f"  {key}")
        return 1
    print(f"all {n} arrays equal bit for bit ({n_cases} cases)")
    return 0


def _equal(a: np.ndarray, b: np.ndarray) -> bool:
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    if a.dtype.kind == "f":
        return bool(np.array_equal(a.reshape(-1).view(np.uint8), b.reshape(-1).view(np.uint8)))
    return bool(np.array_equal(a, b))


if __name__ == "__main__":
    sys.exit(main())
