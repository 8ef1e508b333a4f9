"""Typed settings: environment variables, validation, help for every field."""

from __future__ import annotations

import pytest

from app.web.settings import PLACEHOLDER_SECRET, Settings


def test_settings_read_the_environment():
    env = {
        "DATABASE_URL": "sqlite:///x.sqlite3",
        "RDYN_CLIP_SPEED": "20",
        "RDYN_SELECTION_WORKERS": "1",
        "RDYN_COOKIE_SECURE": "true",
    }
    settings = Settings.from_env(env)
    assert settings.database_url == "sqlite:///x.sqlite3" and settings.clip_speed == 20.0
    assert settings.selection_workers == 1 and settings.cookie_secure is True
    assert Settings.from_env({}).database_url == "sqlite:///data/rdyn.sqlite3"


def test_placeholder_secret_is_refused_outside_development():
    assert Settings.from_env({}).secret_key == PLACEHOLDER_SECRET
    with pytest.raises(ValueError, match="placeholder"):
        Settings.from_env({"RDYN_ENVIRONMENT": "production"})
    ok = Settings.from_env({"RDYN_ENVIRONMENT": "production", "RDYN_SECRET_KEY": "s3cret"})
    assert ok.environment == "production"


def test_bad_values_are_refused_and_every_setting_has_help():
    with pytest.raises(ValueError, match="RDYN_CLIP_SPEED"):
        Settings.from_env({"RDYN_CLIP_SPEED": "fast"})
    with pytest.raises(ValueError):
        Settings.from_env({"RDYN_SELECTION_WORKERS": "0"})
    assert all(help_line for *_, help_line in Settings.describe())


def test_the_clip_speed_is_rendered_into_the_participant_page(make_env, tmp_path):
    env = make_env()
    page = env.client().get("/s/test")
    assert page.status_code == 200 and 'data-clip-speed="1.0"' in page.text
