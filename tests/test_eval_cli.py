"""``irisnav eval`` on the rendered scenes: its figures, and the fit settings it is given (``--fit-set``) are the
ones it runs with; a bad setting is a clear error, not a silent default."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from irisnav.evaluate import main


def test_eval_scenes_reports_figures_and_applies_fit_settings(tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "eval.json"
    args = ["--scenes", "paper360", "--frames", "6", "--orientation-scene", "", "--json", str(out)]
    assert main(args) == 0
    plain = json.loads(out.read_text())["tracking"]["paper360"]
    assert plain["frames"] == 6 and plain["lost"] == 0 and plain["mean_px"] < 0.1
    # a confidence gate no fit can pass: every frame lost, so the setting reached the fit stage
    assert main([*args, "--fit-set", "min_confidence=0.999"]) == 0
    gated = json.loads(out.read_text())["tracking"]["paper360"]
    assert gated["lost"] == 6
    capsys.readouterr()
    assert main([*args, "--fit-set", "no_such_setting=1"]) == 2
    assert "no_such_setting" in capsys.readouterr().err
