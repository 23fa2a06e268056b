"""Typed settings from TOML: one reader for every settings file, one error format.

A bad file is an ``InputError`` in one line naming the file and the key: ``FILE: a.b: unknown
key`` for a misspelt or unknown key (named before the "missing" error the same typo causes),
``FILE: a.b: <reason>`` for a wrong value, ``FILE: not valid TOML (...)`` for a syntax error.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import TypeVar

from pydantic import BaseModel, ValidationError

from hevmpc.errors import InputError

Model = TypeVar("Model", bound=BaseModel)


def describe_validation_error(exc: ValidationError) -> str:
    """``where: what`` of the most telling error (an unknown key first)."""
    errors = sorted(exc.errors(), key=lambda e: e["type"] != "extra_forbidden")
    first = errors[0]
    where = ".".join(str(p) for p in first["loc"]) or "(top level)"
    message = "unknown key" if first["type"] == "extra_forbidden" else first["msg"]
    return f"{where}: {message}"


def validate_toml(model: type[Model], text: str, source: str) -> Model:
    """Parse ``text`` as TOML and validate it as ``model``; errors name ``source``."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{source}: not valid TOML ({exc})") from None
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise InputError(f"{source}: {describe_validation_error(exc)}") from None


def read_settings_text(path: str | Path, what: str) -> str:
    """A settings file's text (a UTF-8 byte-order mark is accepted)."""
    try:
        return Path(path).read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise InputError(f"{path}: cannot read {what} ({exc.strerror})") from None
