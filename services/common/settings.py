"""Settings precedence: defaults < TOML config file < command-line flags."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, TypeVar

import msgspec

from services.common.errors import BadInput

S = TypeVar("S", bound=msgspec.Struct)


def load_settings(cls: type[S], path: str | Path | None = None, overrides: dict[str, Any] | None = None,
                  section: str | None = None) -> S:
    """Build ``cls`` from its defaults, then ``path`` (TOML; optionally one ``[section]``), then ``overrides``.

    Unknown or mistyped keys raise :class:`BadInput` naming the key and the file.
    """
    data: dict[str, Any] = {}
    where = "settings"
    if path is not None:
        p = Path(path)
        where = str(p)
        try:
            raw = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise BadInput(f"config file {p} does not exist") from None
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise BadInput(f"config file {p} cannot be read: {exc}") from None
        if section is not None:
            raw = raw.get(section, {})
            where = f"{p} [{section}]"
        data.update(raw)
    for k, v in (overrides or {}).items():
        if v is not None:
            data[k] = v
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
