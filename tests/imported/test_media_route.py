"""GET /media/{checksum}/{path}: a study's imported media, typed, ranged, and nothing else."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # starlette prefers httpx2; httpx works
    from fastapi.testclient import TestClient

from app.study import migrate
from app.study.db import make_engine, make_sessionmaker, transaction
from app.study.models import Study
from app.web.app import create_app
from app.web.security import CONTENT_SECURITY_POLICY
from app.web.settings import Settings


@pytest.fixture
def served(imported, tmp_path: Path):  # noqa: ANN201
    """(client, database): an app whose one study uses a tiny imported database with a video."""
    db = imported(video=True)
    url = f"sqlite:///{tmp_path / 'study.sqlite3'}"
    migrate.upgrade(url)
    engine = make_engine(url)
    config = {"query_db": str(tmp_path / "db.npz"), "query_db_checksum": db.checksum}
    with transaction(make_sessionmaker(engine)) as session:
        session.add(Study(slug="media", name="Media", status="open", config=config))
    engine.dispose()
    settings = Settings(environment="test", secret_key="not-a-placeholder", database_url=url)
    client = TestClient(create_app(settings))  # no lifespan: the route needs no warm-up
    yield client, db
    client.close()


def test_types_and_bytes(served, tmp_path: Path) -> None:
    client, db = served
    video = client.get(db.clip(2, 0)["src"])
    assert video.status_code == 200 and video.headers["content-type"] == "video/webm"
    assert video.content == (tmp_path / "task" / "clip.webm").read_bytes()
    assert video.headers["accept-ranges"] == "bytes"
    assert video.headers["content-security-policy"] == CONTENT_SECURITY_POLICY  # unchanged
    assert video.headers["x-content-type-options"] == "nosniff"
    frame = client.get(db.clip(1, 0)["frames"][2])
    assert frame.status_code == 200 and frame.headers["content-type"] == "image/png"
    assert frame.content == (tmp_path / "task" / "frames" / "n0" / "f2.png").read_bytes()


def test_ranges(served, tmp_path: Path) -> None:
    client, db = served
    src, data = db.clip(2, 0)["src"], (tmp_path / "task" / "clip.webm").read_bytes()
    part = client.get(src, headers={"Range": "bytes=10-19"})
    assert part.status_code == 206 and part.content == data[10:20]
    assert part.headers["content-range"] == f"bytes 10-19/{len(data)}"
    tail = client.get(src, headers={"Range": "bytes=-5"})
    assert tail.status_code == 206 and tail.content == data[-5:]
    open_end = client.get(src, headers={"Range": f"bytes={len(data) - 3}-"})
    assert open_end.status_code == 206 and open_end.content == data[-3:]
    beyond = client.get(src, headers={"Range": f"bytes={len(data)}-{len(data) + 9}"})
    assert beyond.status_code == 416 and beyond.headers["content-range"] == f"bytes */{len(data)}"


def test_only_listed_files_of_known_databases(served, tmp_path: Path) -> None:
    client, db = served
    (tmp_path / "secret.png").write_bytes(
        (tmp_path / "task" / "frames" / "n0" / "f0.png").read_bytes()
    )
    base = f"/media/{db.checksum}"
    for path in (
        f"{base}/../secret.png",
        f"{base}/%2e%2e/secret.png",
        f"{base}/frames/n0/..%2f..%2f..%2fsecret.png",
        f"{base}/spec.yaml",  # in the folder, not a media file of the database
        f"{base}/traj/a.json",
        f"{base}//etc/passwd",
        f"/media/{'0' * 64}/clip.webm",  # no study uses such a database
        "/media/not-a-checksum/clip.webm",
    ):
        assert client.get(path).status_code == 404, path
    frame = tmp_path / "task" / "frames" / "n0" / "f1.png"
    frame.write_bytes(frame.read_bytes() + b"\0")  # changed since the import
    assert client.get(db.clip(1, 0)["frames"][1]).status_code == 404
    assert client.get(db.clip(1, 0)["frames"][0]).status_code == 200
