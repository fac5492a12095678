"""Every stage, capture included, takes the same flags: settings (--config, --set) and Zenoh (mode, endpoints,
config file, cell and camera), as its real --help shows them."""

from __future__ import annotations

import subprocess
import sys

import pytest

COMMON = ("--config", "--set", "--mode", "--connect", "--listen", "--zenoh-config", "--cell", "--camera",
          "--name", "--verbose")


@pytest.mark.parametrize("stage", ["capture", "detect", "fit", "pose", "arm", "recorder"])
def test_every_stage_takes_the_common_flags(stage: str) -> None:
    out = subprocess.run([sys.executable, "-m", f"services.{stage}", "--help"], capture_output=True, text=True,
                         timeout=60, check=True).stdout
    missing = [f for f in COMMON if f not in out]
    assert not missing, f"services.{stage} --help lacks {missing}"


def test_capture_takes_set_overrides_and_names_a_bad_key() -> None:
    from services.capture.__main__ import build_parser
    from services.capture.config import CaptureConfig
    from services.common.errors import BadInput
    from services.common.stage import stage_settings

    args = build_parser().parse_args(["--source", "images:x", "--set", "pixel_format=\"mono8\"", "--rate", "5"])
    cfg = stage_settings(CaptureConfig, args, "capture", {"source": args.source, "rate": args.rate})
    assert cfg.pixel_format == "mono8" and cfg.rate == 5.0 and cfg.source == "images:x"
    bad = build_parser().parse_args(["--set", "pixel_fromat=\"mono8\""])
    with pytest.raises(BadInput, match="pixel_fromat"):
        stage_settings(CaptureConfig, bad, "capture", {})
