"""Typed settings from TOML: one reader for every settings file, one error format.

A bad file is an ``InputError`` in one line naming the file and the key: ``FILE: a.b: unknown
key`` for a misspelt or unknown key (named before the "missing" error the same typo causes),
``FILE: a.b: <reason>`` for a wrong value, ``FILE: not valid TOML (...)`` for a syntax error,
``FILE: cannot read WHAT (...)`` for a missing, unreadable or binary file.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, TypeVar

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


def parse_toml(text: str, source: str) -> dict[str, Any]:
    """``text`` as TOML tables; a syntax error names ``source``."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{source}: not valid TOML ({exc})") from None


def validate_data(model: type[Model], data: dict[str, Any], source: str) -> Model:
    """``data`` (parsed TOML) validated as ``model``; errors name ``source``."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise InputError(f"{source}: {describe_validation_error(exc)}") from None


def validate_toml(model: type[Model], text: str, source: str) -> Model:
    """Parse ``text`` as TOML and validate it as ``model``; errors name ``source``."""
    return validate_data(model, parse_toml(text, source), source)


def merged_over(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """``overrides`` laid over ``base``: tables merged key by key, any other value replaced (an
    unknown key is kept, for the validation to name)."""
    merged = dict(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = merged_over(merged[key], value)
        else:
            merged[key] = value
    return merged


def read_settings_text(path: str | Path, what: str) -> str:
    """A settings file's text (a UTF-8 byte-order mark is accepted); a file that cannot be read or
    is not UTF-8 text (a binary file given by mistake) is an ``InputError`` naming it."""
    try:
        return Path(path).read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise InputError(f"{path}: cannot read {what} ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: cannot read {what} (not UTF-8 text at byte {exc.start})") from None
