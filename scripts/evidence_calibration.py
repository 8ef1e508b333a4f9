"""Calibrate the per-participant Bayes factors for switching (issue 29, item 2).

Runs simulated users through active learning (random features, k = 2, s = 2, d = 5 by
default) for two groups of ground truths and tracks, every query, the log Bayes factors of the
study model against one mode and against no switching (:mod:`app.core.evidence`):

* ``one_mode``: truths with one mode (the usual draw with w_2 := w_1; a k = 2 user whose two
  modes are equal answers exactly as a k = 1 user);
* ``distinct``: the usual draw (N(0, 1) entries, two distinct modes and transitions).

A truth "favours switching" at threshold t when min(log_bf_one_mode, log_bf_no_switch) > t.
Writes results-<group>.csv, share.png (the share above 1 and 2.3 over queries) and
summary.json into --out, and prints a Markdown summary.

    PYTHONPATH=$PWD python scripts/evidence_calibration.py --seed 7 --out results/evidence-7
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from app.core.acquisition import Screening
from app.core.evidence import THRESHOLDS
from app.core.experiment import ExperimentConfig, random_feature_database, run_experiment
from app.core.model import Array, ModelSpec
from app.core.users import draw_ground_truth
from app.experiments import report

GROUPS = ("one_mode", "distinct")
COLUMNS = ("log_bf_switching", "log_bf_one_mode", "log_bf_no_switch")


def draw_truths(spec: ModelSpec, group: str, count: int, rng: np.random.Generator) -> list[Array]:
    """``count`` truths of ``group``: the usual N(0, 1) draw, with w_2 := w_1 for one_mode."""
    truths = [draw_ground_truth(spec, rng) for _ in range(count)]
    if group == "one_mode":
        d = spec.features
        for t in truths:
            t[d : 2 * d] = t[:d]
    return truths


def share_curves(rows: list[dict], queries: int) -> dict[str, dict[float, list[float]]]:
    """Per column and threshold, the share of truths above it after every query (0..Q)."""
    by_it: dict[int, list[dict]] = {}
    for row in rows:
        by_it.setdefault(row["iteration"], []).append(row)
    return {
        col: {
            t: [float(np.mean([r[col] > t for r in by_it[i]])) for i in range(queries + 1)]
            for t in THRESHOLDS
        }
        for col in COLUMNS
    }


def checkpoint_stats(rows: list[dict], at: int) -> dict:
    """Mean ± SE of each column at query ``at``, the shares above each threshold, the worst."""
    last = [r for r in rows if r["iteration"] == at]
    out: dict = {"truths": len(last)}
    for col in COLUMNS:
        x = np.array([r[col] for r in last])
        out[col] = {
            "mean": float(x.mean()),
            "se": float(x.std(ddof=1) / np.sqrt(x.size)) if x.size > 1 else float("nan"),
            "min": float(x.min()),
            "argmin": int(last[int(x.argmin())]["truth"]),
            "max": float(x.max()),
            "argmax": int(last[int(x.argmax())]["truth"]),
            **{f"share_above_{t:g}": float(np.mean(x > t)) for t in THRESHOLDS},
        }
    return out


def plot_shares(curves: dict[str, dict], path: Path, title: str) -> None:
    """The share of truths above 1 and 2.3 over queries, per group: favouring switching
    (min of both Bayes factors), then each Bayes factor alone."""
    plt = report.plt
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2), sharey=True)
    styles = {1.0: "-", 2.3: "--"}
    colours = {"one_mode": "tab:blue", "distinct": "tab:red"}
    names = {
        "log_bf_switching": "favours switching (min of both)",
        "log_bf_one_mode": "log BF against one mode",
        "log_bf_no_switch": "log BF against no switching",
    }
    for ax, col in zip(axes, COLUMNS, strict=True):
        for group, c in curves.items():
            for t, share in c[col].items():
                ax.plot(share, styles[t], color=colours[group], label=f"{group}: > {t:g}")
        ax.axhline(0.05, color="grey", lw=0.8, ls=":")
        ax.axhline(0.70, color="grey", lw=0.8, ls=":")
        ax.set_xlabel("queries answered")
        ax.set_title(names[col], fontsize=9)
    axes[0].set_ylabel("share of truths")
    axes[0].set_ylim(-0.02, 1.02)
    axes[0].legend(fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_group(args: argparse.Namespace, group: str, features: Array, spec: ModelSpec) -> list:
    seq = np.random.SeedSequence([args.seed, GROUPS.index(group)])
    truth_seq, run_seq = seq.spawn(2)
    truths = draw_truths(spec, group, args.truths, np.random.default_rng(truth_seq))
    config = ExperimentConfig(
        acquisition=args.acquisition,
        user=args.user,
        queries=args.queries,
        truths=args.truths,
        samples=args.samples,
        seed=int(run_seq.generate_state(1)[0]),
        threads=args.threads,
        screen=Screening(*args.screen),
        sampler_options={"mode_jumps": True},
        evidence=True,
    )
    rows = run_experiment(features, spec, config, truths=truths)
    for row in rows:
        row["log_bf_switching"] = min(row["log_bf_one_mode"], row["log_bf_no_switch"])
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--truths", type=int, default=30, help="truths per group")
    ap.add_argument("--queries", type=int, default=40)
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--database-size", type=int, default=10000)
    ap.add_argument("--screen", type=lambda t: tuple(map(int, t.split(":"))), default=(128, 256))
    ap.add_argument("--user", choices=("noisy", "oracle"), default="noisy")
    ap.add_argument("--acquisition", default="information")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--groups", default=",".join(GROUPS))
    ap.add_argument("--out", type=Path, default=Path("results/evidence-calibration"))
    ap.add_argument(
        "--plot-only", action="store_true", help="redraw share.png from --out's results-*.csv"
    )
    args = ap.parse_args()
    title = (
        f"random features k=2 s=2 d=5, {args.user} users, {args.truths} truths per group, "
        f"seed {args.seed}"
    )
    if args.plot_only:
        curves = {
            g: share_curves(report.read_csv(args.out / f"results-{g}.csv"), args.queries)
            for g in args.groups.split(",")
        }
        plot_shares(curves, args.out / "share.png", title)
        return
    spec = ModelSpec.create(2, 5, 2)
    features = random_feature_database(
        args.database_size, spec, np.random.default_rng([args.seed, 7])
    )
    args.out.mkdir(parents=True, exist_ok=True)
    summary: dict = {"args": {k: str(v) for k, v in vars(args).items()}, "groups": {}}
    curves = {}
    for group in args.groups.split(","):
        t0 = time.perf_counter()
        rows = run_group(args, group, features, spec)
        seconds = time.perf_counter() - t0
        report.write_csv(args.out / f"results-{group}.csv", rows, {"group": group})
        curves[group] = share_curves(rows, args.queries)
        at = sorted({c for c in (10, 20, 40, 60, 100) if c <= args.queries} | {args.queries})
        summary["groups"][group] = {
            "seconds": seconds,
            "evidence_seconds": float(sum(r.get("evidence_seconds", 0.0) for r in rows)),
            "update_seconds": float(sum(r["update_seconds"] for r in rows)),
            **{str(q): checkpoint_stats(rows, q) for q in at},
            "share_curve": {c: {f"{t:g}": v for t, v in curves[group][c].items()} for c in COLUMNS},
        }
        print_group(group, summary["groups"][group], at, seconds)
    plot_shares(curves, args.out / "share.png", title)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"wrote {args.out}/summary.json, share.png, results-*.csv")


def print_group(group: str, stats: dict, at: list[int], seconds: float) -> None:
    print(f"\n## {group} ({stats[str(at[-1])]['truths']} truths, {seconds:.0f} s)\n")
    print("| queries | log BF | mean ± SE | worst (lowest) | highest | > 1 | > 2.3 |")
    print("|---|---|---|---|---|---|---|")
    for q in at:
        for col in COLUMNS:
            s = stats[str(q)][col]
            print(
                f"| {q} | {col} | {s['mean']:.2f} ± {s['se']:.2f} | {s['min']:.2f} "
                f"(#{s['argmin']}) | {s['max']:.2f} (#{s['argmax']}) | "
                f"{s['share_above_1']:.0%} | {s['share_above_2.3']:.0%} |"
            )


if __name__ == "__main__":
    main()
