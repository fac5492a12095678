"""services.detect.core: letterbox geometry, layouts, decoding, NMS, choosing the eye, the crop."""

from __future__ import annotations

import numpy as np
import pytest

from services.detect.core import (
    Detection,
    LetterboxInfo,
    ModelError,
    batched_nms,
    check_output,
    choose_eye,
    class_ids,
    crop_margin,
    decode_end2end,
    decode_yolov5,
    decode_yolov8,
    detect_layout,
    eye_region_crop,
    letterbox,
    nms,
    parse_imgsz,
    parse_names,
    postprocess,
    to_input_tensor,
)


def test_letterbox_1080p_to_320_scales_and_centres() -> None:
    img = np.zeros((1080, 1920, 3), np.uint8)
    img[500:580, 900:1020] = 255  # a bright patch: must land where the mapping says
    out, lb = letterbox(img, (320, 320))
    assert out.shape == (320, 320, 3)
    assert lb.scale == pytest.approx(1 / 6)
    assert (lb.pad_x, lb.pad_y) == (0, 70)
    assert out[0, 0].tolist() == [114, 114, 114] and out[69, 160].tolist() == [114, 114, 114]
    ys, xs = np.nonzero(out[:, :, 0] > 200)
    assert xs.min() == pytest.approx(900 / 6, abs=1) and xs.max() == pytest.approx(1020 / 6, abs=1)
    assert ys.min() == pytest.approx(500 / 6 + 70, abs=1) and ys.max() == pytest.approx(580 / 6 + 70, abs=1)


def test_letterbox_portrait_pads_left_right_and_keeps_exact_size() -> None:
    out, lb = letterbox(np.zeros((333, 111, 3), np.uint8), (320, 320))
    assert out.shape == (320, 320, 3)
    assert lb.pad_y == 0 and lb.pad_x == 106  # content 107 px wide: (320 - 107) / 2 = 106.5, rounded down


def test_input_tensor_is_rgb_nchw_unit_range() -> None:
    img = np.zeros((2, 3, 3), np.uint8)
    img[..., 0] = 255  # blue in BGR
    t = to_input_tensor(img)
    assert t.shape == (1, 3, 2, 3) and t.dtype == np.float32
    assert t[0, 2].max() == pytest.approx(1.0) and t[0, 0].max() == 0.0


@pytest.mark.parametrize(("shape", "meta", "layout"), [
    ((1, 6, 2100), {}, "yolov8"),
    ((1, 6, "anchors"), {}, "yolov8"),
    (("batch", 6, 8400), {}, "yolov8"),
    ((1, 25200, 7), {}, "yolov5"),
    ((1, "n", 7), {}, "yolov5"),
    ((1, 300, 6), {}, "end2end"),
    ((1, 300, 6), {"end2end": "True"}, "end2end"),
    ((1, 6, 6), {"layout": "yolov8"}, "yolov8"),
])
def test_detect_layout(shape: tuple[object, ...], meta: dict[str, str], layout: str) -> None:
    assert detect_layout(shape, meta, 2) == layout  # type: ignore[arg-type]


@pytest.mark.parametrize(("shape", "meta", "words"), [
    ((1, 5, 2100), {}, "[1, 5, 2100]"),
    ((1, 2100), {}, "[1, 2100]"),
    ((2, 6, 2100), {}, "[2, 6, 2100]"),
    ((1, 6, 6), {}, "ambiguous"),
    ((1, 6, 2100), {"layout": "yolov5"}, "does not fit"),
    ((1, 6, 2100), {"layout": "ssd"}, "unknown"),
])
def test_detect_layout_rejects_unknown_shapes_clearly(shape: tuple[object, ...], meta: dict[str, str],
                                                     words: str) -> None:
    with pytest.raises(ModelError, match=words.replace("[", r"\[").replace("]", r"\]")):
        detect_layout(shape, meta, 2)  # type: ignore[arg-type]


def test_check_output_rejects_actual_shape_not_fitting_layout() -> None:
    with pytest.raises(ModelError, match=r"\[1, 7, 10\]"):
        check_output(np.zeros((1, 7, 10), np.float32), "yolov8", 2)


def test_decode_yolov8_multilabel_cxcywh() -> None:
    rows = np.array([[100, 50, 20, 10, 0.9, 0.6],   # iris and sclera both above 0.5
                     [10, 10, 4, 4, 0.1, 0.2]], np.float32)  # below threshold
    boxes, scores, cls = decode_yolov8(rows, 0.5)
    assert cls.tolist() == [0, 1]
    assert scores.tolist() == pytest.approx([0.9, 0.6])
    assert boxes[0].tolist() == pytest.approx([90, 45, 110, 55])


def test_decode_yolov5_multiplies_objectness() -> None:
    rows = np.array([[100, 50, 20, 10, 0.8, 0.25, 1.0], [5, 5, 2, 2, 0.3, 1.0, 1.0]], np.float32)
    boxes, scores, cls = decode_yolov5(rows, 0.5)
    assert cls.tolist() == [1] and scores.tolist() == pytest.approx([0.8])
    assert boxes[0].tolist() == pytest.approx([90, 45, 110, 55])


def test_decode_end2end_xyxy_score_class() -> None:
    rows = np.array([[1, 2, 30, 40, 0.7, 1.0], [0, 0, 0, 0, 0.0, 0.0]], np.float32)
    boxes, scores, cls = decode_end2end(rows, 0.25)
    assert boxes.tolist() == [[1, 2, 30, 40]] and cls.tolist() == [1] and scores.tolist() == pytest.approx([0.7])


def test_nms_suppresses_overlaps_and_keeps_best_first() -> None:
    boxes = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [20, 20, 30, 30]], np.float32)
    keep = nms(boxes, np.array([0.5, 0.9, 0.7], np.float32), 0.5)
    assert keep.tolist() == [1, 2]


def test_batched_nms_never_suppresses_across_classes() -> None:
    boxes = np.array([[0, 0, 10, 10], [0, 0, 10, 10], [0.5, 0, 10, 10]], np.float32)
    keep = batched_nms(boxes, np.array([0.9, 0.8, 0.7], np.float32), np.array([0, 1, 0]), 0.5)
    assert keep.tolist() == [0, 1]


def test_postprocess_maps_back_to_frame_and_clips() -> None:
    lb = LetterboxInfo(scale=0.5, pad_x=0, pad_y=40)
    out = np.zeros((1, 6, 3), np.float32)
    out[0, :, 0] = [100, 100, 20, 20, 0.9, 0.0]    # iris: frame (180, 100)-(220, 140)
    out[0, :, 1] = [5, 45, 20, 20, 0.0, 0.8]       # sclera crossing the left edge -> clipped at 0
    dets = postprocess(out, "yolov8", 2, lb, (640, 480), conf=0.25, iou=0.5)
    assert [d.class_id for d in dets] == [0, 1]
    assert (dets[0].x0, dets[0].y0, dets[0].x1, dets[0].y1) == pytest.approx((180, 100, 220, 140))
    assert dets[1].x0 == 0.0 and dets[1].x1 == pytest.approx(30)


def test_parse_metadata() -> None:
    assert parse_names("{0: 'iris', 1: 'sclera'}") == {0: "iris", 1: "sclera"}
    assert parse_names("['sclera', 'iris']") == {0: "sclera", 1: "iris"}
    assert class_ids({0: "sclera", 1: "Iris"}) == (1, 0)
    assert parse_imgsz("[320, 384]") == (320, 384) and parse_imgsz("640") == (640, 640)
    with pytest.raises(ModelError, match="names"):
        parse_names("{0: iris}")
    with pytest.raises(ModelError, match="lack sclera"):
        class_ids({0: "iris", 1: "pupil"})
    with pytest.raises(ModelError, match="imgsz"):
        parse_imgsz("[320]")


def det(c: int, s: float, x0: float, y0: float, x1: float, y1: float) -> Detection:
    return Detection(c, s, x0, y0, x1, y1)


def test_choose_eye_takes_the_iris_inside_the_best_pair() -> None:
    sclera = det(1, 0.9, 100, 100, 300, 200)
    inside = det(0, 0.6, 180, 120, 240, 180)
    outside = det(0, 0.95, 500, 500, 560, 560)  # a dark disc elsewhere, scored higher
    assert choose_eye([outside, sclera, inside], 0, 1) == (inside, sclera)


def test_choose_eye_without_pairs_keeps_the_single_best() -> None:
    iris = det(0, 0.7, 0, 0, 10, 10)
    sclera = det(1, 0.5, 100, 100, 200, 200)
    assert choose_eye([sclera, iris], 0, 1) == (iris, None)
    assert choose_eye([sclera], 0, 1) == (None, sclera)
    assert choose_eye([], 0, 1) == (None, None)


def test_crop_grows_iris_box_within_sclera_and_image() -> None:
    iris = det(0, 0.9, 100, 100, 140, 140)  # 40 px
    assert eye_region_crop((640, 480), iris, None, 0.5) == (80, 80, 160, 160)
    sclera = det(1, 0.9, 60, 110, 220, 130)  # thinner than the iris (eyelids): never cuts the iris
    assert eye_region_crop((640, 480), iris, sclera, 0.5) == (80, 100, 160, 140)
    assert eye_region_crop((150, 150), iris, None, 0.5) == (80, 80, 150, 150)
    assert eye_region_crop((640, 480), None, sclera, 0.5) == (60, 110, 220, 130)
    assert eye_region_crop((640, 480), None, None, 0.5) is None


def test_the_crop_is_wider_around_an_iris_box_that_may_hold_a_pupil() -> None:
    iris = det(0, 0.9, 100, 100, 120, 120)  # 20 px
    eye = det(1, 0.9, 30, 90, 190, 130)  # 160 px: 8 iris boxes wide, more than an eye opening is (a pupil's box)
    assert crop_margin(iris, eye, 0.5, 1.5, 3.4) == 1.5
    assert crop_margin(iris, det(1, 0.9, 70, 90, 130, 130), 0.5, 1.5, 3.4) == 0.5  # 3 boxes wide: an iris' box
    assert crop_margin(iris, None, 0.5, 1.5, 3.4) == 0.5
    assert crop_margin(None, eye, 0.5, 1.5, 3.4) == 0.5
    assert crop_margin(iris, eye, 2.0, 1.5, 3.4) == 2.0  # never narrower than the usual margin
    # the limbus around that pupil (up to 3.4 of the box across) fits in the crop, which the eye box still cuts
    assert eye_region_crop((640, 480), iris, eye, crop_margin(iris, eye, 0.5, 1.5, 3.4)) == (70, 90, 150, 130)


def test_zoom_window_only_for_a_small_or_missing_iris() -> None:
    from services.detect.core import zoom_window

    frame, inp = (1920, 1080), (320, 320)  # letterbox scale 1/6
    eye = Detection(1, 0.8, 780.0, 530.0, 930.0, 666.0)  # 150 px wide
    small = Detection(0, 0.3, 820.0, 560.0, 886.0, 630.0)  # 66 px: 11 px in the input
    big = Detection(0, 0.9, 700.0, 400.0, 900.0, 600.0)  # 200 px: 33 px in the input
    win = zoom_window(frame, inp, small, eye, 20.0, 1.8)
    assert win == (720, 463, 990, 733)  # 1.8 x 150 = 270 px square about the eye box's centre (855, 598)
    assert zoom_window(frame, inp, None, eye, 20.0, 1.8) == win  # eye without an iris
    assert zoom_window(frame, inp, big, eye, 20.0, 1.8) is None  # the iris is big enough
    assert zoom_window(frame, inp, small, None, 20.0, 1.8) is None  # no eye box to zoom on
    huge_eye = Detection(1, 0.8, 100.0, 100.0, 1000.0, 900.0)
    assert zoom_window(frame, inp, None, huge_eye, 20.0, 1.8) is None  # would not magnify 1.5 x
    corner = Detection(1, 0.8, 0.0, 0.0, 100.0, 80.0)
    x0, y0, x1, y1 = zoom_window(frame, inp, None, corner, 20.0, 1.8) or (0, 0, 0, 0)
    assert (x0, y0) == (0, 0) and x1 == 140 and y1 == 130  # clipped to the frame
