"""Rerun outputs: the recording stream with its sinks (an .rrd file, the loopback-bound live server
of :mod:`services.recorder.rerun_tool`, an already running viewer) and the default blueprint. The
SDK itself writes nothing but the chosen outputs.

Memory: the SDK holds what is logged only until its batcher hands it to the sinks (a few MB in
flight), except for one thing that grows for the life of a file sink: the footer's manifest of every
chunk written (~2 KB per chunk; the batcher cuts one chunk per entity, ~36 of them, every 200 ms, and
each explicit flush cuts more: ~30 MB a minute at 60 frames/s). The recorder therefore writes the
.rrd without a footer unless ``rrd_footer`` asks for it; ``irisnav log repair`` adds one later."""

from __future__ import annotations

import logging
import subprocess
import uuid

import rerun as rr
import rerun.blueprint as rrb

from services.recorder import core
from services.recorder.config import RecorderConfig, check_writable
from services.recorder.rerun_tool import check_viewer, server_url

log = logging.getLogger("irisnav.recorder")

APPLICATION_ID = "irisnav"
CLOSE_TIMEOUT_S = 10.0


def default_blueprint() -> rrb.Blueprint:
    """Camera view with overlays and the warnings log on the left; the 3D scene and the time series
    on the right; the time panel on the frame sequence."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(name="camera", origin=core.IMAGE),
                rrb.TextLogView(name="warnings", origin=core.LOG),
                row_shares=[3, 1],
            ),
            rrb.Vertical(
                rrb.Spatial3DView(name="scene (robot base, mm)", origin=core.WORLD),
                rrb.Horizontal(
                    rrb.TimeSeriesView(name="stage latency (ms)", origin=f"{core.METRICS}/latency_ms"),
                    rrb.TimeSeriesView(name="capture to publish (ms)", origin=f"{core.METRICS}/e2e_ms"),
                ),
                rrb.Horizontal(
                    rrb.TimeSeriesView(name="fit and pose", contents=[f"{core.METRICS}/fit/**",
                                                                       f"{core.METRICS}/pose/**"]),
                    rrb.TimeSeriesView(name="arm", origin=f"{core.METRICS}/arm"),
                    rrb.TimeSeriesView(name="skipped frames", origin=f"{core.METRICS}/skipped"),
                ),
                row_shares=[3, 1, 1],
            ),
            column_shares=[1, 1],
        ),
        rrb.TimePanel(timeline="seq"),
        collapse_panels=False,
    )


def open_recording(cfg: RecorderConfig, server: subprocess.Popen[bytes] | None) -> rr.RecordingStream | None:
    """A recording stream whose sinks are the configured outputs (None if Rerun has none).

    Only the messages' own times are timelines (``seq`` and ``stamp``): the SDK's wall-clock
    ``log_time`` is turned off.
    """
    sinks: list[rr.FileSink | rr.GrpcSink] = []
    if cfg.rrd:
        # the footer's chunk manifest would grow in memory for the whole run (RecorderConfig.rrd_footer)
        sinks.append(rr.FileSink(str(check_writable(cfg.rrd, "rrd file")), write_footer=cfg.rrd_footer))
        if not cfg.rrd_footer:
            log.info("%s is written without Rerun's footer (its chunk manifest would grow in memory for the whole "
                     "run; rrd_footer=true to write it): `irisnav log repair %s` makes an indexed copy",
                     cfg.rrd, cfg.rrd)
    if server is not None:
        sinks.append(rr.GrpcSink(server_url(cfg)))
    if cfg.viewer_url:
        check_viewer(cfg.viewer_url)
        sinks.append(rr.GrpcSink(cfg.viewer_url))
    if not sinks:
        return None
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4())
    rec.set_log_time_enabled(False)
    rec.set_sinks(*sinks, default_blueprint=default_blueprint())
    for path, archetype in core.static_entities():
        rec.log(path, archetype, static=True)
    return rec


def close_recording(rec: rr.RecordingStream) -> None:
    """Flush everything logged and finish the file sink (with ``rrd_footer``, its footer makes the .rrd
    indexable)."""
    try:
        rec.flush(timeout_sec=CLOSE_TIMEOUT_S)
    except RuntimeError as exc:  # a viewer that went away; the file sink is flushed all the same
        log.warning("not everything reached the viewer: %s", exc)
    rec.disconnect()
