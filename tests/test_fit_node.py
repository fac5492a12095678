"""services.fit.node.FitNode: one IrisFit per Regions, header copied; bad input counted, logged once,
answered with a not-found IrisFit, never an exception."""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import msgspec
import numpy as np
import pytest

from schemas import Box, Crop, Header, IrisFit, Regions, decode, encode
from schemas.image import RawImage
from services.fit.config import FitConfig
from services.fit.node import FitNode
from services.sim.scenes import get_scene
from tests.nodeutil import only_message
from tests.test_fit_core import Shot, shots

HEADER = Header(seq=42, stamp_ns=1_700_000_000_000, frame_id="cam0")


@pytest.fixture(scope="module")
def shot() -> Shot:
    return shots(get_scene("paper360"), 3, seed=11)[1]


def box(label: str, b: tuple[float, float, float, float], class_id: int = 0) -> Box:
    return Box(label=label, class_id=class_id, score=0.9, x0=b[0], y0=b[1], x1=b[2], y1=b[3])


def regions(s: Shot, *, boxes: tuple[Box, ...] | None = None, crop: Crop | None | bool = True) -> Regions:
    """The Regions detect would send for ``s`` (boxes and/or crop replaceable)."""
    if boxes is None:
        assert s.sclera_box is not None
        boxes = (box("iris", s.iris_box), box("sclera", s.sclera_box, 1))
    if crop is True:
        h, w = s.crop.shape[:2]
        crop = Crop(x0=s.offset[0], y0=s.offset[1], width=w, height=h, encoding="bgr8", data=s.crop.tobytes())
    return Regions(header=HEADER, image_width=640, image_height=360, boxes=boxes, crop=crop or None)


def only_fit(out: Sequence[tuple[str, object]]) -> IrisFit:
    return only_message(out, "iris", IrisFit)


def iris_error(msg: IrisFit, s: Shot) -> float:
    assert msg.iris is not None
    return math.hypot(msg.iris.cx - s.truth.iris.cx, msg.iris.cy - s.truth.iris.cy)


def test_fits_the_iris_and_copies_the_header(shot: Shot) -> None:
    node = FitNode()
    msg = only_fit(node.handle("regions", regions(shot), now_ns=0))
    assert msg.header == HEADER
    assert msg.found and msg.iris is not None and not msg.reason
    assert iris_error(msg, shot) <= 0.1
    assert msg.iris.a >= msg.iris.b > 0 and 0.0 <= msg.iris.angle_deg < 180.0
    assert msg.sclera_center_px is not None and shot.truth.sclera_center_px is not None
    assert math.dist(msg.sclera_center_px, shot.truth.sclera_center_px) <= 1.0
    assert msg.inliers >= 0.8 * FitConfig().rays and 0.5 < msg.confidence <= 1.0 and msg.residual_px < 0.5
    assert node.counters == {"received.regions": 1, "published.iris": 1, "found": 1, "track.started": 1}
    payload, encoding = encode(msg)
    assert decode(IrisFit, payload, encoding) == msg


def test_a_box_the_detector_is_unsure_of_makes_no_sure_iris(shot: Shot) -> None:
    """The iris box's detection score scales the confidence (full above 0.4, none at 0.15): the same clear eye in a
    box scored 0.3 is found less sure, in one scored 0.16 (a speculum's wire loop on a real drape scored 0.2-0.3) it
    is lost rather than tracked."""
    assert shot.sclera_box is not None

    def fit_with_score(score: float) -> IrisFit:
        iris = Box(label="iris", class_id=0, score=score, x0=shot.iris_box[0], y0=shot.iris_box[1],
                   x1=shot.iris_box[2], y1=shot.iris_box[3])
        return only_fit(FitNode().handle("regions", regions(shot, boxes=(iris, box("sclera", shot.sclera_box, 1))),
                                         now_ns=0))

    sure, unsure, lost = fit_with_score(0.9), fit_with_score(0.3), fit_with_score(0.16)
    assert sure.found and unsure.found and unsure.confidence == pytest.approx(sure.confidence * 0.6)
    assert not lost.found and lost.reason == "low_confidence"


def test_mono_crop(shot: Shot) -> None:
    gray = shot.crop.min(axis=2)
    h, w = gray.shape
    crop = Crop(x0=shot.offset[0], y0=shot.offset[1], width=w, height=h, encoding="mono8", data=gray.tobytes())
    msg = only_fit(FitNode().handle("regions", regions(shot, crop=crop), now_ns=0))
    assert msg.found and iris_error(msg, shot) <= 0.1


def test_no_iris_box_is_a_not_found_frame(shot: Shot) -> None:
    node = FitNode()
    assert shot.sclera_box is not None
    msg = only_fit(node.handle("regions", regions(shot, boxes=(box("sclera", shot.sclera_box, 1),)), now_ns=0))
    assert not msg.found and msg.iris is None and msg.reason == "no_iris_box" and msg.header == HEADER
    assert node.counters["not_found.no_iris_box"] == 1 and node.counters["published.iris"] == 1
    empty = only_fit(node.handle("regions", regions(shot, boxes=(), crop=False), now_ns=0))
    assert empty.reason == "no_iris_box"


def _bad_cases(s: Shot) -> dict[str, Regions]:
    ox, oy = s.offset
    h, w = s.crop.shape[:2]
    x0, y0, x1, y1 = s.iris_box
    data = s.crop.tobytes()
    return {
        "bad_box": regions(s, boxes=(box("iris", (math.nan, y0, x1, y1)),)),
        "empty_box": regions(s, boxes=(box("iris", (x1, y0, x0, y1)),)),
        "no_crop": regions(s, crop=False),
        "wrong_size": regions(s, crop=Crop(x0=ox, y0=oy, width=w, height=h, encoding="bgr8", data=data[:-5])),
        "zero_size": regions(s, crop=Crop(x0=ox, y0=oy, width=0, height=h, encoding="bgr8", data=b"")),
        "crop_smaller": regions(s, crop=Crop(x0=ox, y0=oy, width=20, height=20, encoding="bgr8",
                                             data=s.crop[:20, :20].tobytes())),
        "box_outside": regions(s, boxes=(box("iris", (x0 + w, y0, x1 + w, y1)),)),
    }


REASONS = {"bad_box": "bad_box", "empty_box": "bad_box", "no_crop": "no_crop", "wrong_size": "bad_crop",
           "zero_size": "bad_crop", "crop_smaller": "crop_too_small", "box_outside": "box_outside_crop"}


@pytest.mark.parametrize("case", sorted(REASONS))
def test_bad_input_is_counted_logged_and_answered(case: str, shot: Shot, caplog: pytest.LogCaptureFixture) -> None:
    node = FitNode()
    with caplog.at_level(logging.WARNING, logger="irisnav.fit"):
        msg = only_fit(node.handle("regions", _bad_cases(shot)[case], now_ns=0))
    reason = REASONS[case]
    assert not msg.found and msg.iris is None and msg.reason == reason and msg.header == HEADER
    assert node.counters[f"rejected.{reason}"] == 1 and node.counters["published.iris"] == 1
    lines = [r for r in caplog.records if r.name == "irisnav.fit"]
    assert len(lines) == 1 and reason in lines[0].getMessage() and "seq 42" in lines[0].getMessage()


def test_bad_sclera_box_is_dropped_and_the_iris_still_fitted(shot: Shot, caplog: pytest.LogCaptureFixture) -> None:
    node = FitNode()
    boxes = (box("iris", shot.iris_box), box("sclera", (math.inf, 0.0, 10.0, 10.0), 1))
    with caplog.at_level(logging.WARNING, logger="irisnav.fit"):
        msg = only_fit(node.handle("regions", regions(shot, boxes=boxes), now_ns=0))
    assert msg.found and msg.sclera_center_px is None and iris_error(msg, shot) <= 0.1
    assert node.counters["rejected.bad_sclera_box"] == 1 and node.counters["found"] == 1
    assert len([r for r in caplog.records if "bad_sclera_box" in r.getMessage()]) == 1


def test_other_topics_and_types_are_not_answered(shot: Shot) -> None:
    node = FitNode()
    assert node.handle("image", regions(shot), now_ns=0) == []
    raw = RawImage(header=HEADER, width=1, height=1, encoding="mono8", step=1, data=memoryview(b"\x00"))
    assert node.handle("regions", raw, now_ns=0) == []
    assert node.counters == {"ignored.image": 1, "rejected.wrong_type": 1}


def test_bad_config_is_refused() -> None:
    with pytest.raises(ValueError, match="rays"):
        FitNode(msgspec.structs.replace(FitConfig(), rays=3))


def test_every_frame_gets_an_answer_in_order(shot: Shot) -> None:
    """A stream mixing good and bad Regions: one IrisFit each, seq preserved."""
    node = FitNode()
    stream = [regions(shot), regions(shot, crop=False), regions(shot, boxes=())]
    seqs = []
    for i, r in enumerate(stream):
        r = msgspec.structs.replace(r, header=msgspec.structs.replace(HEADER, seq=i))
        seqs.append(only_fit(node.handle("regions", r, now_ns=0)).header.seq)
    assert seqs == [0, 1, 2] and node.counters["published.iris"] == 3
    assert node.counters["found"] == 1


def test_an_unexpected_error_in_the_fit_is_contained(shot: Shot, monkeypatch: pytest.MonkeyPatch,
                                                     caplog: pytest.LogCaptureFixture) -> None:
    def broken(*args: object, **kwargs: object) -> None:
        raise np.linalg.LinAlgError("singular")

    monkeypatch.setattr("services.fit.node.fit_iris", broken)
    node = FitNode()
    with caplog.at_level(logging.WARNING, logger="irisnav.fit"):
        msg = only_fit(node.handle("regions", regions(shot), now_ns=0))
    assert not msg.found and msg.reason == "fit_error" and node.counters["rejected.fit_error"] == 1
    assert len([r for r in caplog.records if r.name == "irisnav.fit"]) == 1
