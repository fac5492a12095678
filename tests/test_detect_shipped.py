"""The shipped model (services/detect/models/irisnav_yolo.onnx) against rendered ground truth and the
real photos: what the rest of the pipeline relies on. Thresholds sit below what the model measured
(see irisnav_yolo.json beside it) with room for the small samples used here."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from irisnav.training.cli import EVAL_SEED, held_out, run_eval
from irisnav.training.data import synth_sample
from irisnav.training.realcheck import check_real
from schemas import Header, RawImage, Regions
from services.detect.config import SHIPPED_MODEL, DetectConfig
from services.detect.core import Detector
from services.detect.node import DetectNode, open_detector

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real-eyes"


@pytest.fixture(scope="module")
def detector() -> Detector:
    return open_detector(DetectConfig())


def test_shipped_model_file_metadata_and_report(detector: Detector) -> None:
    assert SHIPPED_MODEL.stat().st_size <= 8 * 2**20
    assert (detector.layout, detector.imgsz, detector.names) == ("yolov8", (320, 320), {0: "iris", 1: "sclera"})
    assert detector.metadata["task"] == "detect" and detector.metadata["stride"] == "32"
    out = detector.session.get_outputs()[0].shape
    assert out == [1, 6, 40 * 40 + 20 * 20 + 10 * 10]
    report = json.loads(SHIPPED_MODEL.with_suffix(".json").read_text())
    assert report["command"].startswith("irisnav train-detector")
    assert report["eval_seed"] == EVAL_SEED and report["heldout"]["images"] >= 1000


def test_shipped_model_on_held_out_synthetic_frames(detector: Detector) -> None:
    m = run_eval(detector, held_out(40, synth_sample, 320))
    # measured on the 1000-frame held-out set: iris found 0.79, crop holds iris 0.77, AP50 0.81, AP50-95 0.60,
    # median centre error 3.2 % of the iris; on these 40: 0.71, 0.63, 0.77, 0.58, 1.8 % (the set is hard: a
    # fifth of its irises are under 10 px after the letterbox)
    assert m.iris_found >= 0.6
    assert m.center_error_rel["median"] <= 0.06
    assert m.crop_holds_iris >= 0.55
    assert m.map50 >= 0.65
    assert m.map50_95 >= 0.45


def test_shipped_model_through_the_node_on_a_1080p_scene(detector: Detector) -> None:
    from services.sim.scenes import get_scene

    img, truth = get_scene("shadow1080").render(150)
    assert truth.iris_box is not None
    node = DetectNode(DetectConfig(), detector)
    msg = RawImage(header=Header(seq=1, stamp_ns=0), width=img.shape[1], height=img.shape[0], encoding="bgr8",
                   step=img.shape[1] * 3, data=memoryview(img.tobytes()))
    (topic, regions), = node.handle("image", msg, 0)
    assert topic == "regions" and isinstance(regions, Regions)
    iris = next(b for b in regions.boxes if b.label == "iris")
    tx0, ty0, tx1, ty1 = truth.iris_box
    w = tx1 - tx0
    assert abs((iris.x0 + iris.x1) / 2 - (tx0 + tx1) / 2) < 0.06 * w  # measured 5.3 % (x), the fit refines it
    assert abs((iris.y0 + iris.y1) / 2 - (ty0 + ty1) / 2) < 0.06 * w
    c = regions.crop
    assert c is not None and c.x0 <= tx0 and c.y0 <= ty0 and c.x0 + c.width >= tx1 and c.y0 + c.height >= ty1


def test_shipped_model_on_the_real_photos(detector: Detector, tmp_path: Path) -> None:
    real = check_real(detector, REAL, tmp_path / "sheet.png")
    assert real["images"] == 36
    assert isinstance(real["plausible"], int) and real["plausible"] >= 23  # 25 of 36 when measured
    sheet = cv2.imread(str(tmp_path / "sheet.png"))
    assert sheet is not None and sheet.shape[1] == 6 * 244
    assert np.count_nonzero(sheet) > 0


def test_small_far_eye_is_found_by_zooming_in(detector: Detector) -> None:
    """far1080: a 64 px iris in a 1920x1080 frame is 11 px after the letterbox, and the full-frame pass boxes only
    the eye; the second pass on a window around the eye finds the iris (measured: 20 of 20 frames, centre
    within 2 px). Without the zoom the iris box is missing or too loose for the fit."""
    from services.sim.scenes import get_scene

    img, truth = get_scene("far1080").render(100)
    assert truth.iris_box is not None
    msg = RawImage(header=Header(seq=1, stamp_ns=0), width=img.shape[1], height=img.shape[0], encoding="bgr8",
                   step=img.shape[1] * 3, data=memoryview(img.tobytes()))
    node = DetectNode(DetectConfig(), detector)
    (_, regions), = node.handle("image", msg, 0)
    assert isinstance(regions, Regions) and node.counters["zoom.found"] == 1
    iris = next(b for b in regions.boxes if b.label == "iris")
    tx0, ty0, tx1, ty1 = truth.iris_box
    w = tx1 - tx0
    assert abs((iris.x0 + iris.x1) / 2 - (tx0 + tx1) / 2) < 0.1 * w
    assert abs((iris.x1 - iris.x0) - w) < 0.2 * w
    off = DetectNode(DetectConfig(zoom=False), detector)
    (_, plain), = off.handle("image", msg, 0)
    assert isinstance(plain, Regions) and "zoom.found" not in off.counters
    loose = [b for b in plain.boxes if b.label == "iris" and abs((b.x1 - b.x0) - w) < 0.2 * w]
    assert not loose  # the full-frame pass alone does not box this iris
