"""`rdyn diagnose`: why the truths of a finished `rdyn simulate` run that stayed below an r
threshold were learned badly (mode collapse, label switching, α at the prior, or a truth that
the database cannot identify), from the run's posterior.npz and config.json."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from app.core.model import Array, ModelSpec
from app.core.priors import PAPER_BOUND
from app.experiments import report, worlds
from app.experiments.truths import TruthDiagnosis, diagnose_truth


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``diagnose`` subcommand."""
    p = sub.add_parser("diagnose", help="why truths of a simulate run stayed below an r")
    p.add_argument("run", type=Path, help="a result folder of `rdyn simulate`")
    p.add_argument(
        "--below",
        type=float,
        default=0.3,
        help="diagnose truths whose final r of some w or alpha is below this (default 0.3)",
    )
    p.add_argument("--all", action="store_true", help="diagnose every truth")
    p.set_defaults(func=diagnose)


def rebuild(run: Path) -> tuple[Array, ModelSpec, dict]:
    """The run's query database and model spec, rebuilt from its config.json."""
    meta = json.loads((run / "config.json").read_text())
    if "database_size" not in meta:
        raise SystemExit(f"{run}: config.json predates `rdyn diagnose`; rerun the simulation")
    args = argparse.Namespace(
        world=meta["world"],
        modes=meta["modes"],
        features=meta["features"],
        subqueries=meta["subqueries"],
        transition_prior=meta.get("transition_prior_arg", "uniform"),
        database_size=meta["database_size"],
        database=Path(meta["database_path"]) if meta.get("database_path") else None,
        seed=meta["seed"],
        mode_bias=bool(meta.get("mode_bias", 0)),
    )
    features, spec, _ = worlds.load_world(args)
    return features, spec, meta


def diagnose_run(run: Path, below: float = 0.3, every: bool = False) -> list[dict]:
    """One record per diagnosed truth: its final r and the :class:`TruthDiagnosis` fields."""
    path = run / "posterior.npz"
    if not path.exists():
        raise SystemExit(f"no {path}: rerun `rdyn simulate` with this version to keep posteriors")
    features, spec, meta = rebuild(run)
    rows = report.read_csv(run / "results.csv")
    last = max(int(r["iteration"]) for r in rows)
    final = {int(r["truth"]): r for r in rows if int(r["iteration"]) == last}
    post = np.load(path)
    out = []
    for t, (samples, weights, truth) in enumerate(
        zip(post["samples"], post["weights"], post["truths"], strict=True)
    ):
        r_min = min(float(v) for k, v in final[t].items() if k.startswith("r_"))
        if not every and r_min >= below:
            continue
        diag = diagnose_truth(
            samples.astype(float),
            weights,
            truth,
            spec,
            features,
            user=meta["user"],
            prior_bound=float(meta.get("prior_bound", PAPER_BOUND)),  # runs before: 1
        )
        out.append({"truth": t, "queries": last, "r_min": r_min, **_record(diag)})
    return out


def _record(diag: TruthDiagnosis) -> dict:
    return {
        "verdict": diag.verdict,
        "findings": diag.findings,
        "r": diag.r,
        "r_relabelled": diag.r_relabelled,
        "r_up_to_naming": diag.r_up_to_naming,
        "relabelling": list(diag.relabelling),
        "truth_cos_w": diag.truth_cos_w,
        "truth_disagreement": diag.truth_disagreement,
        "truth_choice_gap": diag.truth_choice_gap,
        "truth_mode_share": diag.truth_mode_share,
        "truth_label_gap": diag.truth_label_gap if np.isfinite(diag.truth_label_gap) else None,
        "posterior_cos_w": diag.posterior_cos_w,
        "posterior_mean_cos_w": diag.posterior_mean_cos_w,
        "posterior_concentration": diag.posterior_concentration,
        "alpha_spread": diag.alpha_spread,
        **_naming_record(diag),
    }


def _naming_record(diag: TruthDiagnosis) -> dict:
    """The naming's entropy and the database's most informative query about it (k ≥ 2)."""
    n = diag.naming
    if n is None:
        return {}
    rate = n.queries_at_best_rate
    return {
        "naming_entropy": n.entropy,
        "naming_best_information": n.best,
        "naming_median_information": n.median,
        "naming_shares": n.shares,
        "naming_queries_at_best_rate": rate if np.isfinite(rate) else None,
    }


def _naming_cell(rec: dict) -> str:
    if "naming_entropy" not in rec:
        return "—"
    return f"{rec['naming_entropy']:.2f} / {rec['naming_best_information']:.3f}"


def table(records: list[dict]) -> str:
    """A Markdown table of diagnosed truths."""
    lines = [
        "| truth | r (w…, α…) | relabelled r | r up to naming | verdict | cos(w1*, w2*) | disagree "
        "| mode share | label gap | post. cos(w) | α spread | naming H / best I (nats) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for rec in records:
        r = ", ".join(f"{v:.2f}" for v in rec["r"].values())
        rr = ", ".join(f"{v:.2f}" for v in rec["r_relabelled"].values())
        rn = ", ".join(f"{v:.2f}" for v in rec["r_up_to_naming"].values())
        share = ", ".join(f"{v:.2f}" for v in rec["truth_mode_share"])
        verdict = "; ".join(rec["findings"]) or "none"
        gap = rec.get("truth_label_gap")
        gap = "—" if gap is None else f"{gap:.3f}"
        lines.append(
            f"| {rec['truth']} | {r} | {rr} | {rn} | {verdict} | {rec['truth_cos_w']:.2f} | "
            f"{rec['truth_disagreement']:.2f} | {share} | {gap} | {rec['posterior_cos_w']:.2f} | "
            f"{rec['alpha_spread']:.2f} | {_naming_cell(rec)} |"
        )
    return "\n".join(lines)


def _ids(truths: list[int]) -> str:
    return ", ".join(f"#{t}" for t in truths) or "none"


def summary(records: list[dict], below: float) -> str:
    """How many diagnosed truths are unidentifiable, learned up to the naming of their modes
    (the finding of that name), or missed otherwise."""
    bad = [rec["truth"] for rec in records if rec["verdict"] == "unidentifiable"]
    low = [rec for rec in records if rec["r_min"] < below and rec["verdict"] != "unidentifiable"]
    named = [rec["truth"] for rec in low if "learned up to naming" in rec["findings"]]
    missed = [rec["truth"] for rec in low if rec["truth"] not in named]
    lines = [
        f"{len(records)} truth(s) diagnosed; {len(bad)} unidentifiable on this database "
        f"({_ids(bad)})",
        f"below r = {below:g} as learned and not unidentifiable: {len(low)}; learned up to the "
        f"naming of their modes (finding 'learned up to naming'): {len(named)} ({_ids(named)}); "
        f"missed: {len(missed)} ({_ids(missed)})",
    ]
    for rec in low:
        if rec["truth"] in named and rec.get("naming_entropy", 0.0) > 0.0:
            rate = rec["naming_queries_at_best_rate"]
            rate = "no query tells anything about it" if rate is None else f"≈ {rate:.0f} queries"
            lines.append(
                f"#{rec['truth']}: the naming is still open, H = {rec['naming_entropy']:.2f} nats "
                f"(ln {len(rec['naming_shares'])} = {math.log(len(rec['naming_shares'])):.2f}: "
                f"all namings alike); the database's most informative query about "
                f"it tells {rec['naming_best_information']:.3f} nats (median "
                f"{rec['naming_median_information']:.4f}): at the best query's rate {rate}"
            )
    if len(records) > 1:
        cols = list(records[0]["r_up_to_naming"])
        means = ", ".join(
            f"{c} {np.mean([rec['r_up_to_naming'][c] for rec in records]):.2f}" for c in cols
        )
        lines.append(f"mean r up to naming over these {len(records)} truths: {means}")
    return "\n".join(lines)


def diagnose(args: argparse.Namespace) -> int:
    """Print the diagnosis table and write diagnosis.json into the run folder."""
    records = diagnose_run(args.run, args.below, args.all)
    (args.run / "diagnosis.json").write_text(json.dumps(records, indent=2))
    if not records:
        print(f"no truth of {args.run} ends with an r below {args.below}")
    else:
        print(table(records))
        print("\n" + summary(records, args.below))
    print(f"wrote {args.run / 'diagnosis.json'}")
    return 0
