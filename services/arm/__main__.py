"""arm: keep the camera on the eye's gaze axis at the stand-off distance, with a UR robot
(ur_rtde) or the simulated UR5e. No motion without an explicit enable on arm/enable; every
command is bounded in speed, acceleration, workspace, jump size and data age.
``python -m services.arm --backend sim|ur [--host HOST]``"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

from services.arm.backend import ArmBackend, ArmConnectError, apply_commands
from services.arm.config import ArmConfig
from services.arm.node import ArmNode
from services.common.bus import Received
from services.common.errors import BadInput
from services.common.run import Service, open_service, publish_traced, service_main
from services.common.run import dispatch as common_dispatch
from services.common.stage import stage_parser, stage_settings


def build_parser() -> argparse.ArgumentParser:
    p = stage_parser("python -m services.arm", __doc__)
    p.add_argument("--backend", choices=["sim", "ur"], help="robot backend (default sim)")
    p.add_argument("--host", help="UR controller address (backend ur)")
    p.add_argument("--standoff-mm", dest="standoff_mm", type=float, help="camera-to-eye distance to hold")
    return p


def make_backend(cfg: ArmConfig) -> ArmBackend:
    if cfg.backend == "ur":
        from services.arm.ur import UrBackend

        return UrBackend(cfg)
    from services.arm.sim import SimUR5e

    return SimUR5e(dt_s=1.0 / cfg.control_rate_hz, clock=time.monotonic)


def dispatch(svc: Service, node: ArmNode, item: Received) -> None:
    """The common dispatch, handing the node the sample's arrival time on the monotonic clock (freshness) and
    on the wall clock (to judge its stamp)."""
    common_dispatch(svc, "arm", node, item, lambda msg: node.handle(
        item.topic, msg, item.arrival_mono_ns or time.monotonic_ns(), item.arrival_ns))


def control_loop(svc: Service, node: ArmNode, backend: ArmBackend, rate_hz: float) -> None:
    period = 1.0 / rate_hz
    next_t = time.monotonic() + period
    while not svc.stop.is_set():
        urgent = False
        while (wait := next_t - time.monotonic()) > 0 and not urgent and not svc.stop.is_set():
            item = svc.inbox.get(timeout=min(wait, period))
            if item is None:
                continue
            dispatch(svc, node, item)
            urgent = item.topic == "arm/enable"  # an e-stop or disable acts at once, not next tick
        if not urgent:  # the regular tick; an urgent one runs in between and leaves the schedule alone
            next_t += period
            if next_t <= time.monotonic():  # fell behind (a busy machine): skip, do not burst
                next_t = time.monotonic() + period
        tick = node.tick(time.monotonic_ns(), backend.state(), time.time_ns())
        result = apply_commands(backend, tick.commands)
        if result.refused:
            svc.counters["command_refused"] += len(result.refused)
            svc.log.debug("backend refused: %s", "; ".join(result.refused))
        publish_traced(svc, "arm", tick.messages, None)
        svc.maybe_report_health(node.counters)


def body(args: argparse.Namespace) -> int:
    cfg = stage_settings(ArmConfig, args, "arm", {"backend": args.backend, "host": args.host,
                                                  "standoff_mm": args.standoff_mm})
    try:
        node = ArmNode(cfg)
    except ValueError as exc:
        raise BadInput(f"arm settings: {exc}") from None
    backend = make_backend(cfg)
    with open_service("arm", args) as svc:
        svc.subscribe("eye", "latest")
        svc.subscribe("arm/enable", "queue")
        svc.ready()
        try:
            backend.connect(cfg.connect_timeout_s)
        except ArmConnectError as exc:
            svc.log.error("cannot connect to the robot (%s); holding still and retrying", exc)
        try:
            control_loop(svc, node, backend, cfg.control_rate_hz)
        finally:
            backend.stop()
            backend.close()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return service_main("arm", body, build_parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())
