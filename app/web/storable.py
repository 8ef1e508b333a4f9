"""One rule for every text and number the server stores from a request (issue 32 item 6).

PostgreSQL text cannot hold a NUL character, no UTF-8 column can hold a lone surrogate (what
a JSON escape such as ``"\\ud800"`` decodes to), and ``NaN``/``Infinity`` (which Python's
``json`` accepts, and ``1e400`` becomes) are not JSON. SQLite stored all of them; PostgreSQL
refused most with the database's own error (naming no field) but stored a NUL inside a JSON
value: one input, two answers. Every request body is checked here
first, whatever the backend: each such value, however deeply nested in a body (dict keys
too), is a 422 naming its field, before any service runs, so nothing is stored.

``StorableModel`` is the base of every request body model (its check runs before the fields'
own); ``check_form`` checks an HTML form's fields the same way; ``check_url``, a dependency of
every route, the path and query parameters (looked up, not stored: PostgreSQL refused a NUL in
a lookup where SQLite answered "not found").
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterator, Mapping
from typing import Any

from fastapi import Request
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ValidationError, model_validator
from pydantic_core import InitErrorDetails, PydanticCustomError

NUL = "contains a NUL character (U+0000), which cannot be stored"
SURROGATE = "contains a lone surrogate (U+D800 to U+DFFF), which is not valid Unicode text"
NON_FINITE = "is not a finite number (NaN and Infinity cannot be stored as JSON)"
KEY = "its key "  # a dict key's problem: "its key contains a NUL character ..."
ERROR_TYPE = "unstorable"
MAX_REPORTED = 10  # a body full of NULs: the first few name the fields
_SURROGATES = re.compile("[\ud800-\udfff]")
_UNSTORABLE = re.compile("[\x00\ud800-\udfff]")

Loc = tuple[str | int, ...]


def text_problem(text: str) -> str | None:
    """Why ``text`` cannot be stored (NUL, lone surrogate), or None when it can."""
    if "\x00" in text:
        return NUL
    if not text.isascii() and _SURROGATES.search(text):
        return SURROGATE
    return None


def printable(key: str) -> str:
    """``key`` with each unstorable character as its ``\\uXXXX`` escape (for a location)."""
    return _UNSTORABLE.sub(lambda m: f"\\u{ord(m.group()):04x}", key)


def problems(value: object, loc: Loc = ()) -> Iterator[tuple[Loc, str]]:
    """Every (location, message) of an unstorable text, key or number in ``value`` (a decoded
    JSON document: dicts, lists, strings, numbers) in document order, a key before its value;
    without recursion (a deeply nested body must not overflow the stack)."""
    stack: list[tuple[Loc, object, str | None]] = [(loc, value, None)]  # None: a value to check
    while stack:
        where, item, found = stack.pop()
        if found is not None:  # a dict key's problem, put on the stack before its value
            yield where, found
        elif isinstance(item, str):
            if (problem := text_problem(item)) is not None:
                yield where, problem
        elif isinstance(item, float):
            if not math.isfinite(item):
                yield where, NON_FINITE
        elif isinstance(item, dict):
            for key, child in reversed(list(item.items())):
                name = printable(key) if isinstance(key, str) else key
                stack.append(((*where, name), child, None))
                if isinstance(key, str) and (problem := text_problem(key)) is not None:
                    stack.append(((*where, name), None, KEY + problem))
        elif isinstance(item, list | tuple):
            stack.extend(((*where, i), child, None) for i, child in reversed(list(enumerate(item))))


def _clean(value: object) -> bool:
    """Whether ``value`` surely holds nothing unstorable, at C speed (the usual case: the walk
    is authoritative, this only skips it): JSON without NaN or Infinity, encodable as UTF-8,
    and no ``\\u0000`` escape in it (a text holding a backslash and "u0000" only costs the
    walk)."""
    try:
        text = json.dumps(value, allow_nan=False, ensure_ascii=False)
        text.encode()
    except (TypeError, ValueError):  # non-finite, a lone surrogate, or not JSON at all
        return False
    return "\\u0000" not in text


def _first(value: object, loc: Loc = ()) -> list[tuple[Loc, str]]:
    if _clean(value):
        return []
    found = []
    for problem in problems(value, loc):
        found.append(problem)
        if len(found) == MAX_REPORTED:
            break
    return found


class StorableModel(BaseModel):
    """A request body: any NUL, lone surrogate or non-finite number in it is refused (each one
    a validation error at its location) before the fields are validated."""

    @model_validator(mode="before")
    @classmethod
    def _storable(cls, data: Any) -> Any:  # noqa: ANN401 - the raw body, of any JSON type
        found = _first(data)
        if found:
            details = [
                InitErrorDetails(type=PydanticCustomError(ERROR_TYPE, message), loc=where, input="")
                for where, message in found
            ]
            raise ValidationError.from_exception_data(cls.__name__, details)
        return data


def _refuse(found: list[tuple[Loc, str]]) -> None:
    """Raise the API's 422 (``RequestValidationError``) for ``found``, if anything."""
    if found:
        errors = [
            {"type": ERROR_TYPE, "loc": where, "msg": message, "input": ""}
            for where, message in found
        ]
        raise RequestValidationError(errors)


def check_form(values: Mapping[str, str]) -> None:
    """Raise a ``RequestValidationError`` (the API's 422) naming each unstorable form field."""
    _refuse(_first(dict(values), ("body",)))


def check_url(request: Request) -> None:
    """Refuse (422) a path or query parameter that holds a NUL (a dependency of every route)."""
    found = []
    for where, items in (
        ("path", request.path_params.items()),
        ("query", request.query_params.multi_items()),
    ):
        for name, value in items:
            found += _first({name: value}, (where,))
    _refuse(found[:MAX_REPORTED])
