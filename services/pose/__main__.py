"""pose: the iris ellipse -> 3D iris centre and gaze normal (exact perspective circle pose, or the
paper's formulas), the two-fold ambiguity resolved by the sclera centre and the eyeball centre (tracked in the
robot base from the arm's reported camera pose, ``arm/state``, when there is one). ``python -m services.pose``"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from services.common.run import service_main
from services.common.stage import run_stage, stage_parser, stage_settings
from services.pose.config import PoseConfig
from services.pose.node import PoseNode


def build_parser() -> argparse.ArgumentParser:
    p = stage_parser("python -m services.pose", __doc__)
    p.add_argument("--method", choices=["exact", "paper"], help="pose formulas (default exact)")
    p.add_argument("--iris-radius-mm", dest="iris_radius_mm", type=float, help="iris (limbus) radius, mm")
    p.add_argument("--eyeball-radius-mm", dest="eyeball_radius_mm", type=float, help="eyeball radius, mm")
    return p


def body(args: argparse.Namespace) -> int:
    flags = {k: getattr(args, k) for k in ("method", "iris_radius_mm", "eyeball_radius_mm")}
    cfg = stage_settings(PoseConfig, args, "pose", flags)
    return run_stage("pose", args, PoseNode(cfg), [("camera_info", "queue"), ("arm/state", "queue"),
                                                        ("iris", "latest")])


def main(argv: Sequence[str] | None = None) -> int:
    return service_main("pose", body, build_parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())
