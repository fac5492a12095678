"""Imports run one way: schemas <- services.common <- services.sim (the simulated world) <- the stages <- the
irisnav tools. No stage imports another stage; nothing below the tools imports irisnav (read from the source)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
STAGES = ("capture", "detect", "fit", "pose", "arm", "recorder")


def imports_of(path: Path) -> set[str]:
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
    return out


def project(mods: set[str]) -> set[str]:
    return {m for m in mods if m.split(".")[0] in ("schemas", "services", "irisnav")}


def layer_of(module: str) -> str:
    parts = module.split(".")
    if parts[0] in ("schemas", "irisnav"):
        return parts[0]
    return f"services.{parts[1]}" if len(parts) > 1 else "services"


ALLOWED: dict[str, tuple[str, ...]] = {
    "schemas": ("schemas",),
    "services.common": ("schemas", "services.common"),
    "services.sim": ("schemas", "services.common", "services.sim"),
    **{f"services.{s}": ("schemas", "services.common", "services.sim", f"services.{s}") for s in STAGES},
}


@pytest.mark.parametrize("layer", sorted(ALLOWED))
def test_imports_run_one_way(layer: str) -> None:
    folder = ROOT.joinpath(*layer.split("."))
    files = sorted(folder.rglob("*.py"))
    assert files, f"no modules in {folder}"
    bad = []
    for f in files:
        for m in project(imports_of(f)):
            if layer_of(m) not in ALLOWED[layer]:
                bad.append(f"{f.relative_to(ROOT)} imports {m}")
    assert not bad, "\n".join(bad)
