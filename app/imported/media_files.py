"""Media files of imported databases: their type (by name and by content), size and SHA-256."""

from __future__ import annotations

import hashlib
from pathlib import Path

CONTENT_TYPES = {
    ".mp4": "video/mp4",
    ".webm": "video/webm",
    ".png": "image/png",
    ".jpg": "image/jpeg",
    ".jpeg": "image/jpeg",
}
"""File name suffix → the content type it is served with."""
VIDEO_SUFFIXES = (".mp4", ".webm")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def content_type(name: str) -> str | None:
    """The content type of a media file name, or None for an unknown type."""
    return CONTENT_TYPES.get(Path(name).suffix.lower())


def sniff(head: bytes) -> str | None:
    """The content type the first bytes of a file show (mp4, webm, png, jpeg), or None."""
    if head.startswith(b"\x89PNG\r\n\x1a\n"):
        return "image/png"
    if head.startswith(b"\xff\xd8\xff"):
        return "image/jpeg"
    if head.startswith(b"\x1a\x45\xdf\xa3"):
        return "video/webm"
    if head[4:8] == b"ftyp":
        return "video/mp4"
    return None


def check_media(path: Path, suffixes: tuple[str, ...]) -> str | None:
    """What is wrong with a media file (missing, unknown or mismatched type), or None."""
    if not path.is_file():
        return "no such file"
    if path.suffix.lower() not in suffixes:
        return f"unknown type {path.suffix or '(none)'!r}; expected one of {', '.join(suffixes)}"
    with open(path, "rb") as fh:
        shown = sniff(fh.read(16))
    if shown != content_type(path.name):
        return f"its content is not {content_type(path.name)} ({shown or 'unrecognised'})"
    return None


def sha256(path: Path) -> str:
    """Hex SHA-256 of a file's bytes (read in 1 MiB blocks)."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of a PNG or JPEG file in pixels (ValueError if unreadable)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return int(im.width), int(im.height)
    except (OSError, UnidentifiedImageError) as exc:
        raise ValueError(f"unreadable image ({exc})") from exc
