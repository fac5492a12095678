"""Imports run one way: schemas <- services.common <- services.sim (the simulated world) <- the stages <- the
irisnav tools; no stage imports another stage; nothing below the tools imports irisnav (docs/ARCHITECTURE.md §4).

The rules are import-linter contracts in pyproject.toml, which `make lint` checks with `lint-imports` (direct
and indirect imports, at any depth of a function). This runs them with the tests too, and checks what
import-linter cannot: that the contracts name every package under services/, so a new one is not left out."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
LIBRARIES = {"services.common", "services.sim"}


def contracts() -> dict[str, dict[str, Any]]:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    return {c["id"]: c for c in config["contracts"]}


def test_the_import_contracts_hold() -> None:
    lint_imports = Path(sys.executable).with_name("lint-imports")
    assert lint_imports.exists(), "import-linter is a dev dependency: pip install -e '.[dev]'"
    r = subprocess.run([str(lint_imports), "--no-cache"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


def test_the_contracts_name_every_package_under_services() -> None:
    packages = {f"services.{p.parent.name}" for p in (ROOT / "services").glob("*/__init__.py")}
    c = contracts()
    layered = {m.strip() for layer in c["layers"]["layers"] for m in layer.split(":")}
    assert packages <= layered, f"not in a layer: {sorted(packages - layered)}"
    assert set(c["stages"]["modules"]) == packages - LIBRARIES, "every stage is independent of the others"
    assert set(c["no-tools-below"]["source_modules"]) == {"services", "schemas"}
