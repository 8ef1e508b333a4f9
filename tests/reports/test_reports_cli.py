"""`rdyn querydb-report` (app.reports.cli): the files it writes, what it prints, and the
files it refuses."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.cli import main
from app.driving.querydb import QueryDatabase
from app.driving.report import database_report, markdown, summary_lines


@pytest.fixture(scope="module")
def saved(tiny_db, tmp_path_factory):
    path = tmp_path_factory.mktemp("db") / "tiny.npz"
    tiny_db.save(path)
    return path


@pytest.fixture(scope="module")
def written(saved, tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "nested" / "out"
    import contextlib
    import io

    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        code = main(
            [
                "querydb-report",
                str(saved),
                "--out",
                str(out),
                "--sheet-queries",
                "2",
                "--sheet-seed",
                "6",
            ]
        )
    return code, out, buffer.getvalue()


def test_the_report_files_hold_the_report_of_the_database(tiny_db, written):
    code, out, _ = written
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "querydb-contact-sheet.png",
        "querydb-report.json",
        "querydb-report.md",
    ]
    report = json.loads((out / "querydb-report.json").read_text())
    expected = json.loads(json.dumps(database_report(tiny_db)))
    sheet = report.pop("contact_sheet")
    assert report == expected
    assert sheet["path"] == "querydb-contact-sheet.png"
    assert sheet["queries"] == sorted(np.random.default_rng(6).choice(9, 2, replace=False).tolist())
    assert (out / "querydb-report.md").read_text() == markdown(expected)
    assert (out / "querydb-contact-sheet.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_it_prints_the_summary_and_the_written_paths(tiny_db, written):
    _, out, printed = written
    lines = printed.splitlines()
    assert lines[:-1] == summary_lines(database_report(tiny_db))
    assert lines[-1] == (
        f"wrote {out / 'querydb-report.json'}, {out / 'querydb-report.md'}, "
        f"{out / 'querydb-contact-sheet.png'}"
    )


def test_a_missing_database_is_an_error_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["querydb-report", str(tmp_path / "absent.npz"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "absent.npz" in err
    assert not out.exists()


def test_a_modified_database_is_refused_with_the_checksum_message(saved, tmp_path, capsys):
    with np.load(saved, allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    arrays["raw_features"] = arrays["raw_features"] + 1e-9
    bad = tmp_path / "modified.npz"
    np.savez(bad, **arrays)
    out = tmp_path / "out"
    assert main(["querydb-report", str(bad), "--out", str(out)]) == 2
    assert "checksum mismatch" in capsys.readouterr().err
    assert not out.exists()
    # The original still loads: the refusal was about the copy's content.
    assert QueryDatabase.load(saved).checksum


def test_the_report_command_needs_a_database_argument(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["querydb-report"])
    assert exc.value.code == 2
    assert "database" in capsys.readouterr().err
