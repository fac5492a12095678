"""Settings and graph files: the one TOML reader and the one conversion to typed settings
(docs/ARCHITECTURE.md §8).

Precedence: defaults < TOML config file < command-line flags. Every error is a :class:`BadInput` that names the
file: a syntax error with its line and column, an unknown or mistyped key with its path (``$.frames``).
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, TypeVar

import msgspec

from services.common.errors import BadInput

S = TypeVar("S", bound=msgspec.Struct)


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
