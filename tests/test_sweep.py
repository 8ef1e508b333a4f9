"""`rdyn sweep SPEC` and `rdyn summarize` on a sweep folder, end to end (real runs, tiny sizes)."""

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from app.experiments import report
from app.experiments.sweep import simulate_parser
from app.experiments.sweep_spec import SpecError, load_sweep

ROOT = Path(__file__).resolve().parents[1]
BASE = """
out = "sweep"
[base]
world = "random"
truths = 2
queries = 3
samples = 60
database_size = 200
evidence = false
threads = 1
"""
GRID = """
[grid]
modes = [1, 2]
acquisition = ["information", "random"]
"""
CELLS = [
    "modes=1,acquisition=information",
    "modes=1,acquisition=random",
    "modes=2,acquisition=information",
    "modes=2,acquisition=random",
]
TINY = "--truths 2 --queries 3 --samples 60 --database-size 200 --no-evidence --threads 1"


def results(path: Path) -> list[dict]:
    """A results CSV without its timing columns (wall and CPU seconds differ between runs)."""
    with path.open(newline="") as fh:
        return [
            {k: v for k, v in row.items() if not k.endswith("_seconds")}
            for row in csv.DictReader(fh)
        ]


def mtimes(folder: Path) -> dict[str, int]:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*")}


def write_spec(folder: Path, text: str, name: str = "spec.toml") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / name).write_text(text)
    return folder / name


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    """A 2 × 2 sweep run once: its spec and folder (tests that change it work on a copy)."""
    spec = write_spec(tmp_path_factory.mktemp("sweep"), BASE + GRID)
    assert main(["sweep", str(spec), "--quiet"]) == 0
    return spec, spec.parent / "sweep"


def copy_of(swept, tmp_path) -> tuple[Path, Path]:
    spec, out = swept
    shutil.copytree(spec.parent, tmp_path / "copy")
    return tmp_path / "copy" / spec.name, tmp_path / "copy" / "sweep"


def test_a_grid_writes_one_folder_per_cell_equal_to_a_direct_simulate(swept, tmp_path):
    spec, out = swept
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == CELLS
    record = json.loads((out / "sweep.json").read_text())
    assert record["keys"] == ["modes", "acquisition"]
    assert [c["name"] for c in record["cells"]] == CELLS
    assert record["cells"][3]["values"] == {"modes": 2, "acquisition": "random"}
    for name in CELLS:
        modes, acquisition = (part.split("=")[1] for part in name.split(","))
        direct = tmp_path / name
        argv = f"simulate {TINY} --modes {modes} --acquisition {acquisition} --quiet"
        assert main([*argv.split(), "--out", str(direct)]) == 0
        assert results(out / name / "results.csv") == results(direct / "results.csv")
        config = json.loads((out / name / "config.json").read_text())
        assert config["modes"] == int(modes) and config["acquisition"] == acquisition


def test_a_rerun_skips_finished_cells_and_reruns_only_a_deleted_one(swept, tmp_path, capsys):
    spec, out = copy_of(swept, tmp_path)
    assert main(["sweep", str(spec), "--quiet"]) == 0  # sweep.json: the spec's new place
    before = mtimes(out)
    capsys.readouterr()
    assert main(["sweep", str(spec), "--quiet"]) == 0
    assert "skipped 4 finished cells" in capsys.readouterr().out
    assert mtimes(out) == before  # nothing rewritten, sweep.json included
    gone = out / CELLS[2] / "results.csv"
    kept = results(gone)
    gone.unlink()
    assert main(["sweep", str(spec), "--dry-run"]) == 0
    listing = capsys.readouterr().out
    assert "4 cells" in listing and "3 finished, 1 unfinished" in listing
    assert main(["sweep", str(spec), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "skipped 3 finished cells" in printed and f"cell 1/1: {CELLS[2]}" in printed
    assert results(gone) == kept
    rerun = mtimes(out)
    for name in (CELLS[0], CELLS[1], CELLS[3]):
        mine = {k: v for k, v in rerun.items() if k.startswith(name + "/")}
        assert mine and all(before[k] == v for k, v in mine.items())
    assert rerun[f"{CELLS[2]}/results.csv"] != before[f"{CELLS[2]}/results.csv"]


def test_changed_settings_are_refused_naming_the_cell_until_fresh(swept, tmp_path, capsys):
    spec, out = copy_of(swept, tmp_path)
    spec.write_text(BASE.replace("samples = 60", "samples = 80") + GRID)
    before = mtimes(out)
    with pytest.raises(SystemExit, match=r"cell modes=1,acquisition=information: .*--samples=60"):
        main(["sweep", str(spec), "--quiet"])
    with pytest.raises(SystemExit, match="--fresh"):
        main(["sweep", str(spec), "--quiet"])
    assert mtimes(out) == before
    capsys.readouterr()
    assert main(["sweep", str(spec), "--dry-run"]) == 0
    assert "4 changed" in capsys.readouterr().out
    assert main(["sweep", str(spec), "--quiet", "--fresh"]) == 0
    config = json.loads((out / CELLS[0] / "config.json").read_text())
    assert config["samples"] == 80
    assert main(["sweep", str(spec), "--quiet"]) == 0
    assert "skipped 4 finished cells" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("text", "name", "message"),
    [
        (
            BASE.replace("samples", "sampels") + GRID,
            "spec.toml",
            "base: unknown option 'sampels'.*did you mean 'samples'",
        ),
        (
            BASE + GRID.replace("[1, 2]", '[1, "two"]'),
            "spec.toml",
            "cell modes=two,acquisition=information: argument --modes/-k: invalid int value: 'two'",
        ),
        (
            BASE + GRID.replace('"random"]', '"randm"]'),
            "spec.toml",
            "cell modes=1,acquisition=randm: argument --acquisition: invalid choice: 'randm'",
        ),
        (BASE + GRID.replace("[1, 2]", "[]"), "spec.toml", "grid: 'modes' is an empty list"),
        (BASE + GRID.replace("[1, 2]", "[1, 1]"), "spec.toml", "'modes' repeats the value 1"),
        (BASE + GRID.replace("[1, 2]", "2"), "spec.toml", "'modes' must be a list"),
        (BASE + GRID + "queries = [3, 4]\n", "spec.toml", "'queries' is in both base and grid"),
        (
            BASE.replace("database_size", "database-size") + GRID + "database_size = [200]\n",
            "spec.toml",
            "'database_size' is in both base and grid",
        ),
        (BASE + 'out = "x"\n' + GRID, "spec.toml", "base: 'out' is not a cell setting.*--out"),
        (
            BASE + "database-size = 300\n" + GRID,
            "spec.toml",
            "base: 'database_size' and 'database-size' are the same option",
        ),
        (BASE + "workers = 2\n" + GRID, "spec.toml", "'workers' is not a cell setting"),
        (BASE + "fresh = true\n" + GRID, "spec.toml", "'fresh' is not a cell setting"),
        (BASE + "evidence_x = 1\n" + GRID, "spec.toml", "unknown option 'evidence_x'"),
        (
            BASE.replace("evidence = false", 'evidence = "no"') + GRID,
            "spec.toml",
            "'evidence' is a flag: true or false",
        ),
        (BASE + "seed = [1, 2]\n" + GRID, "spec.toml", "'seed' takes one value.*goes in grid"),
        (BASE, "spec.toml", "grid must be a non-empty table of lists"),
        ("name = 'x'\n" + BASE + GRID, "spec.toml", "unknown key 'name'"),
        (BASE + GRID + "modes = [3]\n", "spec.toml", "not valid TOML"),
        ("out: sweep\nbase: {truths: 2\ngrid: {modes: [1]}\n", "spec.yaml", "not valid YAML"),
        ("- 1\n- 2\n", "spec.yaml", "expected a mapping"),
        (BASE + GRID, "spec.json", "a .toml, .yaml or .yml file"),
    ],
)
def test_spec_errors_are_clear_and_nothing_is_written(tmp_path, text, name, message):
    spec = write_spec(tmp_path / "specs", text, name)
    with pytest.raises(SystemExit, match=message) as err:
        main(["sweep", str(spec)])
    assert str(spec) in str(err.value)
    assert sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*")) == [
        "specs",
        f"specs/{name}",
    ]


def test_a_missing_spec_and_no_out_are_refused(tmp_path):
    with pytest.raises(SystemExit, match="cannot read the sweep spec"):
        main(["sweep", str(tmp_path / "none.toml")])
    spec = write_spec(tmp_path, BASE.replace('out = "sweep"', "") + GRID)
    with pytest.raises(SystemExit, match="no out"):
        main(["sweep", str(spec)])
    assert [p.name for p in tmp_path.iterdir()] == ["spec.toml"]


def test_yaml_and_toml_give_the_same_cells(tmp_path):
    toml = write_spec(tmp_path, BASE + GRID)
    yaml_text = """
out: sweep
base: {world: random, truths: 2, queries: 3, samples: 60, database-size: 200,
       evidence: false, threads: 1}
grid:
  modes: [1, 2]
  acquisition: [information, random]
"""
    yaml = write_spec(tmp_path, yaml_text, "spec.yaml")
    a, b = load_sweep(toml, simulate_parser()), load_sweep(yaml, simulate_parser())
    assert [(c.name, c.argv) for c in a.cells] == [(c.name, c.argv) for c in b.cells]
    assert [c.name for c in a.cells] == CELLS and a.out == b.out == tmp_path / "sweep"
    assert a.cells[0].argv[-2:] == ["--modes=1", "--acquisition=information"]


def test_flags_values_and_folder_names(tmp_path):
    spec = write_spec(
        tmp_path,
        'out = "/abs/sweep"\n[base]\nweak_answers = true\nmode_bias = false\nmode-jumps = false\n'
        '[grid]\ntransition_prior = ["uniform", "[[0.9, 0.1], [0.1, 0.9]]"]\n'
        "prior_bound = [-1.5, 2.0]\n",
    )
    sweep = load_sweep(spec, simulate_parser())
    assert sweep.out == Path("/abs/sweep")
    first = sweep.cells[0]
    assert first.argv == [
        "--weak-answers",
        "--no-mode-jumps",
        "--transition-prior=uniform",
        "--prior-bound=-1.5",
    ]
    args = simulate_parser().parse_args(first.argv)
    assert args.weak_answers and not args.mode_bias and args.mode_jumps is False
    assert args.prior_bound == -1.5
    names = [c.name for c in sweep.cells]
    assert names[0] == "transition_prior=uniform,prior_bound=-1.5"
    assert len(set(names)) == 4
    assert all(set(n) <= set("abcdefghijklmnopqrstuvwxyz0123456789_=,.+-") for n in names)
    assert sweep.cells[2].values["transition_prior"] == "[[0.9, 0.1], [0.1, 0.9]]"


def test_workers_and_scheduler_pass_through_only_where_simulate_has_them(swept, tmp_path):
    spec, _ = copy_of(swept, tmp_path)
    options = {s for a in simulate_parser()._actions for s in a.option_strings}
    out = tmp_path / "workers"
    if "--workers" in options:  # issue 31's parallel simulate
        assert main(["sweep", str(spec), "--out", str(out), "--workers", "1", "--quiet"]) == 0
        for name in CELLS:
            assert results(out / name / "results.csv") == results(swept[1] / name / "results.csv")
    else:
        with pytest.raises(SystemExit, match="this rdyn simulate has no --workers option"):
            main(["sweep", str(spec), "--out", str(out), "--workers", "2"])
        assert not out.exists()
    if "--scheduler" not in options:
        with pytest.raises(SystemExit, match="no --scheduler option"):
            main(["sweep", str(spec), "--out", str(out), "--scheduler", "tcp://x:8786"])


def test_summarize_a_sweep_folder_one_row_per_cell_csv_and_plot(swept, tmp_path, capsys):
    spec, out = copy_of(swept, tmp_path)
    (out / CELLS[1] / "results.csv").unlink()
    capsys.readouterr()
    plot = tmp_path / "grid.png"
    assert main(["summarize", str(out), "--at", "1,3", "--plot", str(plot)]) == 0
    table = capsys.readouterr().out
    assert "| modes | acquisition | r of | truths | 1 queries | 3 queries |" in table
    assert "3 of 4 cells finished" in table
    assert "| 1 | random | unfinished | – | – | – |" in table
    lines = [line for line in table.splitlines() if line.startswith(("| 1 |", "| 2 |"))]
    assert len(lines) == 1 + 1 + 3 + 3  # w1; unfinished; w1, w2, alpha1 for each k = 2 cell
    for name in (CELLS[0], CELLS[2], CELLS[3]):
        modes, acquisition = (part.split("=")[1] for part in name.split(","))
        direct = report.summary_table({"x": report.read_csv(out / name / "results.csv")}, [1, 3])
        row = next(line for line in direct.splitlines() if line.startswith("| x | w1 |"))
        assert f"| {modes} | {acquisition} | w1{row[len('| x | w1') :]}" in table
    assert plot.stat().st_size > 20_000
    with (out / "summary.csv").open(newline="") as fh:
        summary = list(csv.DictReader(fh))
    assert len(summary) == 4 * 2
    assert [r["status"] for r in summary].count("unfinished") == 2
    row = next(r for r in summary if r["cell"] == CELLS[3] and r["queries"] == "3")
    rows = [r for r in results(out / CELLS[3] / "results.csv") if r["iteration"] == "3"]
    values = [float(r["r_alpha1"]) for r in rows]
    assert float(row["r_alpha1_mean"]) == pytest.approx(np.mean(values))
    assert float(row["r_alpha1_se"]) == pytest.approx(np.std(values, ddof=1) / np.sqrt(2))
    assert float(row["r_alpha1_worst"]) == pytest.approx(min(values))
    assert row["truths"] == "2"
    first = next(r for r in summary if r["cell"] == CELLS[0])
    assert first["r_w2_mean"] == "" and first["modes"] == "1"


def test_summarize_sweeps_beside_each_other_takes_their_finished_cells(swept, tmp_path, capsys):
    _, other = copy_of(swept, tmp_path)
    (other / CELLS[0] / "results.csv").unlink()
    capsys.readouterr()
    assert main(["summarize", str(swept[1]), str(other), "--at", "3"]) == 0
    table = capsys.readouterr().out
    assert len([line for line in table.splitlines() if " | w1 | 2 | " in line]) == 4 + 3
    with pytest.raises(SystemExit, match="--against"):
        main(["summarize", str(other), "--against", str(other / CELLS[1])])


def test_ctrl_c_stops_the_sweep_with_finished_cells_intact(tmp_path, capsys):
    base = BASE.replace("queries = 3\n", "").replace("database_size = 200", "database_size = 2000")
    spec = write_spec(tmp_path, base + "[grid]\nqueries = [3, 1900]\n")  # the 2nd: a minute or more
    out = tmp_path / "sweep"
    code = (
        "import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
        "from app.cli import main; sys.exit(main(sys.argv[1:]))"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code, "sweep", str(spec), "--quiet"],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        # a condition, polled: the long cell's simulate has begun its truths (its per-truth
        # store is open, so the interrupt lands where a researcher's Ctrl-C usually does)
        started = out / "queries=1900" / "truths" / "config.json"
        deadline = time.monotonic() + 600  # only a hang catcher: the loop ends on the condition
        while not (started.exists() or proc.poll() is not None or time.monotonic() > deadline):
            time.sleep(0.01)
        assert started.exists()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted: 1 of 2 cells finished" in err and "Traceback" not in err, err
    assert (out / "queries=3" / "results.csv").exists()
    assert not (out / "queries=1900" / "results.csv").exists()
    assert main(["sweep", str(spec), "--dry-run"]) == 0
    assert "1 finished, 1 unfinished" in capsys.readouterr().out


def test_the_example_spec_parses(tmp_path):
    for spec in sorted((ROOT / "examples" / "sweeps").glob("*.*")):
        sweep = load_sweep(spec, simulate_parser())
        assert sweep.cells and sweep.out is not None


def test_load_sweep_raises_spec_errors(tmp_path):
    with pytest.raises(SpecError, match="empty list"):
        load_sweep(write_spec(tmp_path, BASE + GRID.replace("[1, 2]", "[]")), simulate_parser())


def test_a_dry_run_lists_the_cells_and_writes_nothing(tmp_path, capsys):
    spec = write_spec(tmp_path, BASE + GRID)
    assert main(["sweep", str(spec), "--dry-run", "--out", str(tmp_path / "elsewhere")]) == 0
    listing = capsys.readouterr().out
    assert f"4 cells in {tmp_path / 'elsewhere'}: 4 new" in listing
    assert all(f"new  {name}  --world=random" in listing for name in CELLS)
    assert [p.name for p in tmp_path.iterdir()] == ["spec.toml"]


def test_a_cell_folder_with_foreign_files_is_refused(tmp_path):
    spec = write_spec(tmp_path, BASE + GRID)
    foreign = tmp_path / "sweep" / CELLS[1] / "results.csv"
    foreign.parent.mkdir(parents=True)
    foreign.write_text("not from this sweep\n")
    with pytest.raises(SystemExit, match=f"cell {CELLS[1]}: .*files that rdyn sweep did not"):
        main(["sweep", str(spec), "--quiet"])
    assert [p.name for p in (tmp_path / "sweep").iterdir()] == [CELLS[1]]
    assert foreign.read_text() == "not from this sweep\n"


def test_a_cell_with_results_of_only_some_truths_is_unfinished(swept, tmp_path, capsys):
    """An interrupted simulate may write the truths it finished (config.json says how many)."""
    spec, out = copy_of(swept, tmp_path)
    csv_path = out / CELLS[3] / "results.csv"
    lines = csv_path.read_text().splitlines(keepends=True)
    header = lines[0].split(",")
    truth = header.index("truth")
    csv_path.write_text("".join([lines[0]] + [x for x in lines[1:] if x.split(",")[truth] == "0"]))
    capsys.readouterr()
    assert main(["sweep", str(spec), "--dry-run"]) == 0
    assert "3 finished, 1 unfinished" in capsys.readouterr().out
    assert main(["sweep", str(spec), "--quiet"]) == 0
    assert results(csv_path) == results(swept[1] / CELLS[3] / "results.csv")
    config = out / CELLS[2] / "config.json"
    config.write_text(json.dumps({**json.loads(config.read_text()), "finished_truths": 1}))
    assert main(["sweep", str(spec), "--dry-run"]) == 0
    assert "3 finished, 1 unfinished" in capsys.readouterr().out


def test_a_cell_that_never_started_is_new_whatever_its_cell_json(tmp_path, capsys):
    spec = write_spec(tmp_path, BASE + GRID)
    started = tmp_path / "sweep" / CELLS[0] / "cell.json"
    started.parent.mkdir(parents=True)
    started.write_text(json.dumps({"argv": ["--samples=80"]}))
    assert main(["sweep", str(spec), "--dry-run"]) == 0
    assert "4 cells" in (listing := capsys.readouterr().out) and ": 4 new" in listing


def test_an_error_raised_while_handling_ctrl_c_counts_as_the_interrupt():
    from app.experiments.sweep import _from_interrupt

    def converted():
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise RuntimeError("a library's own error") from exc

    def during_cleanup():
        try:
            raise KeyboardInterrupt
        finally:
            raise OSError("cleanup failed")

    for make in (converted, during_cleanup):
        with pytest.raises(Exception) as err:
            make()
        assert _from_interrupt(err.value)
    assert not _from_interrupt(ValueError("a plain failure"))
    try:
        raise ValueError("outer") from ValueError("inner")
    except ValueError as exc:
        assert not _from_interrupt(exc)
