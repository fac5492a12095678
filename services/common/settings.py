"""Settings and graph files: the one TOML reader, the one conversion to typed settings, and the number checks
the settings' ``validate()`` methods share (docs/ARCHITECTURE.md §8).

Precedence: defaults < TOML config file < command-line flags. Every error is a :class:`BadInput` that names the
file: a syntax error with its line and column, an unknown or mistyped key with its path (``$.frames``).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, TypeVar

import msgspec

from services.common.errors import BadInput

S = TypeVar("S", bound=msgspec.Struct)


def check_number(name: str, value: object, ok: Callable[[float], bool], message: str,
                 error: Callable[[str], Exception] = ValueError) -> None:
    """Raise ``error(message.format(name=name, value=value))`` unless ``value`` is a finite number that ``ok``
    accepts. ``message`` is a ``str.format`` template (``{name}``, ``{value}``, ``{value!r}``): each settings class
    keeps its own wording."""
    if not (isinstance(value, int | float) and math.isfinite(value) and ok(value)):
        raise error(message.format(name=name, value=value))


def check_numbers(settings: object, names: Iterable[str], ok: Callable[[float], bool], message: str,
                  error: Callable[[str], Exception] = ValueError) -> None:
    """:func:`check_number` on each of the fields ``names`` of ``settings``, in order (the first bad one raises)."""
    for name in names:
        check_number(name, getattr(settings, name), ok, message, error)


def load_toml(path: str | Path, what: str) -> dict[str, Any]:
    """The TOML file ``path`` as a dict; ``what`` ("config file", "graph file") names it in errors."""
    p = Path(path)
    try:
        return tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise BadInput(f"{what} {p} does not exist") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise BadInput(f"{what} {p} cannot be read: {exc}") from None


def convert(data: dict[str, Any], cls: type[S], where: str) -> S:
    """``data`` as a ``cls``, checked by its ``validate()`` if it has one; errors name ``where`` and the key."""
    try:
        obj = msgspec.convert(data, cls)
    except msgspec.ValidationError as exc:
        raise BadInput(f"{where}: {exc}") from None
    check = getattr(obj, "validate", None)
    if check is not None:
        try:
            check()
        except ValueError as exc:
            raise BadInput(f"{where}: {exc}") from None
    return obj


def load_settings(cls: type[S], path: str | Path | None = None, overrides: dict[str, Any] | None = None,
                  section: str | None = None) -> S:
    """Build ``cls`` from its defaults, then ``path`` (TOML; optionally one ``[section]``), then ``overrides``.

    Unknown or mistyped keys raise :class:`BadInput` naming the key and the file.
    """
    data: dict[str, Any] = {}
    where = "settings"
    if path is not None:
        raw = load_toml(path, "config file")
        where = str(Path(path))
        if section is not None:
            raw = raw.get(section, {})
            where = f"{where} [{section}]"
        data.update(raw)
    data.update({k: v for k, v in (overrides or {}).items() if v is not None})
    return convert(data, cls, where)
