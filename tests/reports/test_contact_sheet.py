"""The contact sheet of a query database (app.reports.contact_sheet): which queries, the
image's layout, and what each panel shows."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pytest
from PIL import Image

from app.driving.dynamics import DT, STEPS
from app.driving.querydb import build_query_database
from app.driving.sampling import MANOEUVRES
from app.reports.contact_sheet import (
    EGO,
    ENV,
    PANEL_HEIGHT,
    SHORT,
    VIEW_HALF_WIDTH,
    contact_sheet,
    draw_segment,
)


def straight(x: float, y0: float = 0.0, v: float = 0.5) -> np.ndarray:
    t = np.arange(STEPS + 1) * DT
    return np.stack(
        [np.full_like(t, x), y0 + v * t, np.full_like(t, np.pi / 2), np.full_like(t, v)], 1
    )


def test_every_manoeuvre_has_a_short_name():
    assert set(SHORT) == set(MANOEUVRES)
    assert len(set(SHORT.values())) == len(SHORT)


def test_queries_are_a_sorted_reproducible_sample(tiny_db, tmp_path):
    a = contact_sheet(tiny_db, tmp_path / "a.png", count=2, seed=1)
    b = contact_sheet(tiny_db, tmp_path / "b.png", count=2, seed=1)
    assert a == b == sorted(set(a)) and len(a) == 2
    expected = sorted(np.random.default_rng(1).choice(9, size=2, replace=False).tolist())
    assert a == expected
    assert (tmp_path / "a.png").read_bytes() == (tmp_path / "b.png").read_bytes()


@pytest.fixture(scope="module")
def three_db():
    return build_query_database(3, subqueries=1, seed=8)


def test_asking_for_more_queries_than_exist_shows_them_all(three_db, tmp_path):
    assert contact_sheet(three_db, tmp_path / "all.png", count=50, seed=0) == [0, 1, 2]


def _pixels(path):
    with Image.open(path) as img:
        assert img.format == "PNG"
        return np.asarray(img.convert("RGB"))


def test_image_size_follows_the_grid_and_unused_panels_stay_blank(three_db, tmp_path):
    out = tmp_path / "deep" / "folder" / "sheet.png"
    contact_sheet(three_db, out, count=3, columns=2, seed=2)  # 2 rows, the second has 1 query
    pixels = _pixels(out)
    h, w, _ = pixels.shape
    nodes = three_db.n_nodes
    assert w == pytest.approx(2 * nodes * 0.45 * 150, abs=1)
    assert h == pytest.approx(2 * 3.15 * 150, abs=1)
    assert np.all(pixels[h // 2 + 20 :, w // 2 + 20 :] == 255)  # the empty half of row 2
    assert (pixels[h // 2 + 20 :, : w // 2 - 20] != 255).any()  # the third query's panels
    assert (pixels[: h // 2 - 20, w // 2 + 20 :] != 255).any()  # the second query's panels


def test_a_one_query_sheet_is_one_filmstrip(tiny_db, tmp_path):
    out = tmp_path / "strip.png"
    contact_sheet(tiny_db, out, count=1, columns=1, seed=5)
    h, w, _ = _pixels(out).shape
    assert (w, h) == (pytest.approx(3 * 0.45 * 150, abs=1), pytest.approx(3.15 * 150, abs=1))


def test_a_panel_shows_both_cars_to_scale_and_titles_collisions_red():
    fig, (free_ax, hit_ax) = plt.subplots(1, 2)
    try:
        ego = straight(0.0)
        draw_segment(free_ax, ego, straight(0.17, y0=0.4), "q0 keep")
        draw_segment(hit_ax, ego, straight(0.0, y0=0.5, v=0.0), "q1A brake")
        assert free_ax.get_title() == "q0 keep" and free_ax.title.get_color() == "black"
        assert hit_ax.title.get_color() == "red"
        assert free_ax.get_xlim() == pytest.approx((-VIEW_HALF_WIDTH, VIEW_HALF_WIDTH))
        mid = 0.5 * (ego[:, 1].min() + ego[:, 1].max())
        assert free_ax.get_ylim() == pytest.approx((mid - PANEL_HEIGHT / 2, mid + PANEL_HEIGHT / 2))
        assert free_ax.get_aspect() == 1.0
        # Six snapshots of each car, in the cars' colours.
        faces = [p.get_facecolor()[:3] for p in free_ax.patches if p.get_zorder() == 4]
        ego_rgb = tuple(int(EGO[i : i + 2], 16) / 255 for i in (1, 3, 5))
        env_rgb = tuple(int(ENV[i : i + 2], 16) / 255 for i in (1, 3, 5))
        assert sum(np.allclose(f, ego_rgb) for f in faces) == 6
        assert sum(np.allclose(f, env_rgb) for f in faces) == 6
    finally:
        plt.close(fig)


def test_first_panel_of_each_query_names_it_and_its_family(tiny_db, tmp_path, monkeypatch):
    """The titles drawn for a query: its index and family on q0, node label and manoeuvre."""
    import app.reports.contact_sheet as sheet

    titles: list[str] = []
    original = sheet.draw_segment

    def recording(ax, ego, env, title):
        titles.append(title)
        original(ax, ego, env, title)

    monkeypatch.setattr(sheet, "draw_segment", recording)
    (q,) = contact_sheet(tiny_db, tmp_path / "one.png", count=1, seed=0)
    family = tiny_db.scenario_families[q]
    manoeuvres = [SHORT[MANOEUVRES[int(m)]] for m in tiny_db.manoeuvre[q]]
    assert titles == [
        f"#{q} {family}\nq0 {manoeuvres[0]}",
        f"\nq1A {manoeuvres[1]}",
        f"\nq1B {manoeuvres[2]}",
    ]
