"""fit: the paper's classical steps inside the detected eye region (thd = mean * k binarization,
edges, convex hulls, largest hull, RANSAC ellipse) and a sub-pixel limbus refinement; publishes
the iris ellipse and the sclera centre. ``python -m services.fit``"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from services.common.run import service_main
from services.common.stage import run_stage, stage_parser, stage_settings
from services.fit.config import FitConfig
from services.fit.node import FitNode


def build_parser() -> argparse.ArgumentParser:
    p = stage_parser("python -m services.fit", __doc__)
    p.add_argument("-k", dest="k", type=float, help="threshold factor: thd = mean(region) * k")
    return p


def body(args: argparse.Namespace) -> int:
    cfg = stage_settings(FitConfig, args, "fit", {"k": args.k})
    return run_stage("fit", args, FitNode(cfg), [("regions", "latest")])


def main(argv: Sequence[str] | None = None) -> int:
    return service_main("fit", body, build_parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())
