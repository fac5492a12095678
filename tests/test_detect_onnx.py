"""services.detect.core.Detector on tiny hand-built ONNX models of each output layout, and the
models it must refuse (unknown layout, wrong metadata, missing file), with clear errors."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from services.detect.core import Detector, ModelError


def const_model(path: Path, output: np.ndarray, metadata: dict[str, str] | None = None, imgsz: int = 320,
                out_shape: Sequence[int | str] | None = None, input_shape: Sequence[int | str] | None = None) -> Path:
    """An ONNX model whose output is ``output`` whatever the image (plus 0 x mean(image), so the
    input is used); ``out_shape`` may declare symbolic dimensions."""
    value = numpy_helper.from_array(output.astype(np.float32), "value")
    nodes = [
        helper.make_node("ReduceMean", ["images"], ["mean"], keepdims=0),
        helper.make_node("Constant", [], ["zero"], value=numpy_helper.from_array(np.array(0.0, np.float32))),
        helper.make_node("Mul", ["mean", "zero"], ["nothing"]),
        helper.make_node("Constant", [], ["value"], value=value),
        helper.make_node("Add", ["value", "nothing"], ["output0"]),
    ]
    graph = helper.make_graph(
        nodes, "const",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, list(input_shape or (1, 3, imgsz, imgsz)))],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, list(out_shape or output.shape))])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    for k, v in (metadata or {}).items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def yolov8_output(boxes: Sequence[tuple[int, float, float, float, float, float]], n: int = 50) -> np.ndarray:
    """[1, 6, n] with rows (cls, score, cx, cy, w, h) in input pixels; other anchors score 0."""
    out = np.zeros((1, 6, n), np.float32)
    for k, (c, s, cx, cy, w, h) in enumerate(boxes):
        out[0, :4, k] = [cx, cy, w, h]
        out[0, 4 + c, k] = s
    return out


FRAME = np.full((360, 640, 3), 90, np.uint8)  # letterboxed to 320: scale 0.5, pad_y 70


def test_yolov8_model_boxes_map_back_to_the_frame(tmp_path: Path) -> None:
    meta = {"names": "{0: 'iris', 1: 'sclera'}", "imgsz": "[320, 320]", "layout": "yolov8", "task": "detect"}
    path = const_model(tmp_path / "m.onnx", yolov8_output([(0, 0.9, 160, 150, 20, 20), (1, 0.8, 160, 150, 80, 40),
                                                           (0, 0.85, 161, 151, 20, 20)]), meta)
    d = Detector(path)
    assert (d.layout, d.imgsz, d.iris_id, d.sclera_id) == ("yolov8", (320, 320), 0, 1)
    assert d.names == {0: "iris", 1: "sclera"}
    dets = d.detect(FRAME)
    assert [x.class_id for x in dets] == [0, 1]  # the duplicate iris was suppressed
    iris = dets[0]
    assert (iris.x0, iris.y0, iris.x1, iris.y1) == pytest.approx((300, 140, 340, 180))
    assert dets[1].size == pytest.approx((160, 80))


def test_yolov8_model_with_symbolic_output_dims_and_no_metadata(tmp_path: Path) -> None:
    path = const_model(tmp_path / "m.onnx", yolov8_output([(1, 0.7, 100, 100, 50, 30)]),
                       out_shape=(1, 6, "anchors"))
    d = Detector(path)
    assert d.layout == "yolov8" and d.names == {0: "iris", 1: "sclera"}
    assert [x.class_id for x in d.detect(FRAME)] == [1]


def test_yolov5_model(tmp_path: Path) -> None:
    out = np.zeros((1, 40, 7), np.float32)
    out[0, 0] = [160, 150, 20, 20, 0.9, 0.95, 0.05]  # iris, objectness 0.9
    out[0, 1] = [160, 150, 20, 20, 0.1, 0.05, 0.95]  # objectness below the 0.15 threshold
    d = Detector(const_model(tmp_path / "m.onnx", out, {"names": "{0: 'iris', 1: 'sclera'}"}))
    dets = d.detect(FRAME)
    assert d.layout == "yolov5" and [x.class_id for x in dets] == [0]
    assert dets[0].score == pytest.approx(0.855, abs=1e-3)
    assert dets[0].center == pytest.approx((320, 160))


def test_end2end_model_from_metadata(tmp_path: Path) -> None:
    out = np.zeros((1, 300, 6), np.float32)
    out[0, 0] = [150, 140, 170, 160, 0.8, 1]  # already xyxy; class 1 = iris in this model's names
    out[0, 1] = [100, 120, 220, 180, 0.6, 0]
    meta = {"names": "{0: 'sclera', 1: 'iris'}", "end2end": "True"}
    d = Detector(const_model(tmp_path / "m.onnx", out, meta))
    assert d.layout == "end2end" and (d.iris_id, d.sclera_id) == (1, 0)
    dets = d.detect(FRAME)
    assert [x.class_id for x in dets] == [1, 0]
    assert (dets[0].x0, dets[0].y0) == pytest.approx((300, 140))


def test_dynamic_input_size_comes_from_metadata(tmp_path: Path) -> None:
    path = const_model(tmp_path / "m.onnx", yolov8_output([(0, 0.9, 192, 192, 20, 20)]),
                       {"imgsz": "[384, 384]"}, input_shape=(1, 3, "h", "w"))
    d = Detector(path)
    assert d.imgsz == (384, 384)
    # 640x360 -> scale 0.6, pad_y 84: input (192, 192) -> frame (320, 180)
    assert d.detect(FRAME)[0].center == pytest.approx((320, 180))


@pytest.mark.parametrize(("shape", "meta", "words"), [
    ((1, 5, 50), {}, r"unknown model output layout \[1, 5, 50\]"),
    ((1, 6, 50), {"layout": "yolov5"}, "does not fit"),
    ((1, 6, 50), {"names": "{0: 'pupil', 1: 'sclera'}"}, "lack iris"),
    ((1, 6, 50), {"names": "[iris]"}, "names"),
])
def test_unusable_models_are_refused_naming_the_file(tmp_path: Path, shape: tuple[int, ...], meta: dict[str, str],
                                                     words: str) -> None:
    path = const_model(tmp_path / "bad.onnx", np.zeros(shape, np.float32), meta)
    with pytest.raises(ModelError, match=words) as err:
        Detector(path)
    assert "bad.onnx" in str(err.value)


def test_missing_and_corrupt_model_files(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="does not exist"):
        Detector(tmp_path / "none.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not an onnx model")
    with pytest.raises(ModelError, match="junk.onnx cannot be loaded"):
        Detector(junk)


def test_detect_rejects_arrays_that_are_not_bgr_images(tmp_path: Path) -> None:
    d = Detector(const_model(tmp_path / "m.onnx", yolov8_output([])))
    for bad in (np.zeros((10, 10), np.uint8), np.zeros((10, 10, 4), np.uint8), np.zeros((10, 10, 3), np.float32),
                np.zeros((0, 10, 3), np.uint8)):
        with pytest.raises(ValueError, match="H x W x 3 uint8"):
            d.detect(bad)
    assert d.detect(FRAME) == []
