"""irisnav.training: loss pieces, assignment, metrics, data set and augmentation, and a
few-step smoke train + ONNX export read back by the runtime (the only place tests import torch)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch  # noqa: E402  (the [train] extra, installed in this project's venv)

from irisnav.training.data import (
    NO_AUGMENT,
    Augment,
    augment,
    batches,
    load_set,
    quarter_turns,
    render_set,
    to_square,
)
from irisnav.training.evaluate import average_precision, evaluate
from services.detect.core import Detection, Detector


def toy_sample(rng: np.random.Generator, size: int) -> tuple[np.ndarray, list[tuple[int, float, float, float, float]]]:
    """A grey frame with a white 'eye' ellipse and a dark 'iris' disc; a quarter of frames have no eye."""
    img = np.full((size, size * 3 // 4, 3), int(rng.integers(60, 160)), np.uint8)
    if rng.random() < 0.25:
        return img, []
    h, w = img.shape[:2]
    r = int(rng.uniform(0.06, 0.12) * w)
    cx, cy = int(rng.uniform(0.35, 0.65) * w), int(rng.uniform(0.35, 0.65) * h)
    ax, ay = int(2.2 * r), int(1.3 * r)
    cv2.ellipse(img, (cx, cy), (ax, ay), 0, 0, 360, (230, 230, 230), -1)
    cv2.circle(img, (cx, cy), r, (30, 40, 60), -1)
    return img, [(0, cx - r - 0.5, cy - r - 0.5, cx + r + 0.5, cy + r + 0.5),
                 (1, cx - ax - 0.5, cy - ay - 0.5, cx + ax + 0.5, cy + ay + 0.5)]


def test_ciou_and_iou() -> None:
    from irisnav.training.loss import box_iou

    a = torch.tensor([[0.0, 0.0, 10.0, 10.0]])
    assert float(box_iou(a, a, ciou=True)[0]) == pytest.approx(1.0, abs=1e-5)
    b = torch.tensor([[5.0, 0.0, 15.0, 10.0]])
    assert float(box_iou(a, b)[0]) == pytest.approx(1 / 3, abs=1e-5)
    assert float(box_iou(a, b, ciou=True)[0]) < 1 / 3  # the centre distance penalty


def test_task_aligned_assignment_picks_cells_inside_the_box() -> None:
    from irisnav.training.loss import assign
    from irisnav.training.model import anchor_points

    pts, strides = anchor_points((64, 64))
    px = pts * strides[:, None]
    n = px.shape[0]
    gt = torch.tensor([[[8.0, 8.0, 40.0, 40.0], [0.0, 0.0, 0.0, 0.0]]])
    pred = torch.cat([px - 12, px + 12], -1)[None]  # every cell predicts a 24 px box around itself
    scores = torch.full((1, n, 2), 0.5)
    t = assign(scores, pred, px, torch.tensor([[1, 0]]), gt, torch.tensor([[True, False]]), topk=5)
    fg = t.fg[0]
    assert 1 <= int(fg.sum()) <= 5
    inside = (px[:, 0] > 8) & (px[:, 0] < 40) & (px[:, 1] > 8) & (px[:, 1] < 40)
    assert bool(inside[fg].all())
    assert torch.equal(t.boxes[0, fg], gt[0, :1].expand(int(fg.sum()), 4))
    assert float(t.scores[0, fg, 0].max()) == 0.0 and float(t.scores[0, fg, 1].min()) > 0.0
    assert float(t.scores[0, ~fg].abs().sum()) == 0.0


def test_a_box_smaller_than_a_cell_still_gets_a_positive() -> None:
    from irisnav.training.loss import assign
    from irisnav.training.model import anchor_points

    pts, strides = anchor_points((64, 64))
    px = pts * strides[:, None]
    n = px.shape[0]
    # 2.5 px, holding no cell centre (stride 8: 20, 28; stride 16: 24, 40; stride 32: 16, 48)
    gt = torch.tensor([[[25.0, 25.0, 27.5, 27.5]]])
    pred = torch.cat([px - 3, px + 3], -1)[None]
    scores = torch.full((1, n, 2), 0.5)
    args = (scores, pred, px, torch.tensor([[0]]), gt, torch.tensor([[True]]))
    strict = assign(*args, topk=3)
    assert int(strict.fg.sum()) == 0  # no cell centre lies inside: the old rule never trains on it
    grown = assign(*args, topk=3, strides=strides)
    fg = grown.fg[0]
    assert 1 <= int(fg.sum()) <= 3
    # only cells whose own cell contains the box centre (26.25, 26.25) are candidates
    assert bool(((px[fg] - 26.25).abs() < strides[fg, None] / 2).all())
    # a box larger than every cell keeps exactly the inside-the-box rule
    big = torch.tensor([[[8.0, 8.0, 40.0, 40.0]]])
    a = assign(scores, pred, px, torch.tensor([[0]]), big, torch.tensor([[True]]), topk=5)
    b = assign(scores, pred, px, torch.tensor([[0]]), big, torch.tensor([[True]]), topk=5, strides=strides)
    assert torch.equal(a.fg, b.fg) or bool(((px[b.fg[0]] > 8) & (px[b.fg[0]] < 40)).all())


def test_average_precision_cases() -> None:
    gts = [[(0, 0.0, 0.0, 10.0, 10.0)], [(0, 20.0, 20.0, 30.0, 30.0)]]
    perfect = [[Detection(0, 0.9, 0, 0, 10, 10)], [Detection(0, 0.8, 20, 20, 30, 30)]]
    assert average_precision(perfect, gts, 0, 0.5) == pytest.approx(1.0)
    half = [[Detection(0, 0.9, 0, 0, 10, 10)], []]
    assert average_precision(half, gts, 0, 0.5) == pytest.approx(51 / 101)  # recall 0.5: 51 of 101 points
    shifted = [[Detection(0, 0.9, 2, 0, 12, 10)], [Detection(0, 0.8, 20, 20, 30, 30)]]  # IoU 8/12
    assert average_precision(shifted, gts, 0, 0.5) == pytest.approx(1.0)
    # at 0.7 the first (higher-scored) box is a false positive: precision 0.5 up to recall 0.5
    assert average_precision(shifted, gts, 0, 0.7) == pytest.approx(0.5 * 51 / 101)
    assert np.isnan(average_precision(perfect, gts, 1, 0.5))


def test_evaluate_centre_error_crop_and_false_eyes() -> None:
    gts = [[(0, 100.0, 100.0, 140.0, 140.0), (1, 60.0, 90.0, 180.0, 150.0)], []]
    preds = [[Detection(0, 0.9, 103, 100, 143, 140), Detection(1, 0.9, 60, 90, 180, 150)],
             [Detection(1, 0.4, 0, 0, 50, 50)]]
    m = evaluate(preds, gts, [(320, 240), (320, 240)], {0: "iris", 1: "sclera"})
    assert m.center_error_px["median"] == pytest.approx(3.0)
    assert m.center_error_rel["median"] == pytest.approx(3.0 / 40)
    assert m.iris_found == 1.0 and m.crop_holds_iris == 1.0 and m.false_eye_rate == 1.0


def test_augment_moves_boxes_with_the_pixels() -> None:
    img = np.zeros((96, 96, 3), np.uint8)
    img[30:50, 40:70] = 255
    boxes = np.array([[0, 40, 30, 70, 50]], np.float32)
    rng = np.random.default_rng(3)
    for _ in range(20):
        out, b = augment(img, boxes, rng, Augment(gain=0.0, gamma=(1.0, 1.0), min_visible=0.99))
        if not len(b):
            continue  # pushed (partly) out of the image: dropped
        ys, xs = np.nonzero(out[:, :, 0] > 127)
        assert b[0, 1:].tolist() == pytest.approx([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], abs=1.0)
    same, b = augment(img, boxes, rng, NO_AUGMENT)
    assert np.array_equal(same, img) and np.array_equal(b, boxes)


@pytest.mark.parametrize("k", [1, 2, 3])
def test_quarter_turns_move_boxes_with_the_pixels(k: int) -> None:
    img = np.zeros((96, 96, 3), np.uint8)
    img[30:50, 40:70] = 255
    out, b = quarter_turns(img, np.array([[1, 40, 30, 70, 50]], np.float32), k)
    ys, xs = np.nonzero(out[:, :, 0] > 127)
    assert b[0].tolist() == [1, xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]
    assert (b[0, 3] - b[0, 1], b[0, 4] - b[0, 2]) == ((30, 20) if k == 2 else (20, 30))


def test_augment_turns_a_share_of_the_images() -> None:
    img = np.zeros((96, 96, 3), np.uint8)
    img[30:50, 40:70] = 255
    boxes = np.array([[0, 40, 30, 70, 50]], np.float32)
    rng = np.random.default_rng(5)
    aug = replace(NO_AUGMENT, turn=0.5)
    tall = 0
    for _ in range(200):
        out, b = augment(img, boxes, rng, aug)
        ys, xs = np.nonzero(out[:, :, 0] > 127)
        assert b[0, 1:].tolist() == [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]
        tall += bool(b[0, 4] - b[0, 2] > b[0, 3] - b[0, 1])
    assert 40 < tall < 95  # a quarter or three-quarter turn: 2/3 of the turned half


def test_render_set_writes_once_and_reuses(tmp_path: Path) -> None:
    ds = render_set(tmp_path / "set", 12, 64, seed=5, fn=toy_sample, workers=1)
    assert ds.images.shape == (12, 64, 64, 3)
    stamp = (tmp_path / "set" / "images.npy").stat().st_mtime_ns
    again = render_set(tmp_path / "set", 12, 64, seed=5, fn=toy_sample, workers=1)
    assert (tmp_path / "set" / "images.npy").stat().st_mtime_ns == stamp
    assert np.array_equal(np.asarray(again.images), np.asarray(load_set(tmp_path / "set").images))
    img, boxes = toy_sample(np.random.default_rng([5, 3]), 64)
    sq, b = to_square(img, boxes, 64)
    assert np.array_equal(np.asarray(ds.images[3]), sq) and np.array_equal(ds.labels(3), b)


def test_smoke_train_and_export_read_back_by_the_runtime(tmp_path: Path) -> None:
    from irisnav.training.export import export_onnx, max_export_error
    from irisnav.training.model import TINY
    from irisnav.training.train import TrainConfig, train

    ds = render_set(tmp_path / "set", 16, 64, seed=1, fn=toy_sample, workers=1)
    fixed = next(batches(ds, 8, np.random.default_rng(0), NO_AUGMENT))
    cfg = TrainConfig(imgsz=64, batch=8, steps=30, minutes=2.0, lr=1e-2, warmup_steps=1, log_every=5, spec=TINY)
    result = train(cfg, iter(lambda: fixed, None))  # the same batch every step: the loss must fall
    losses = [h["loss"] for h in result.history]
    assert result.steps == 30 and losses[-1] < 0.8 * losses[0]
    path = export_onnx(result.model, tmp_path / "m.onnx", 64)
    assert max_export_error(result.model, path, 64) < 1e-4
    d = Detector(path)
    assert (d.layout, d.imgsz, d.names) == ("yolov8", (64, 64), {0: "iris", 1: "sclera"})
    assert d.metadata["task"] == "detect" and d.metadata["stride"] == "32"
    out = d.session.run(None, {"images": np.zeros((1, 3, 64, 64), np.float32)})[0]
    assert out.shape == (1, 6, 8 * 8 + 4 * 4 + 2 * 2)


def test_cli_smoke_trains_exports_evaluates_and_reports(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from irisnav.training.cli import main

    assert main(["--smoke", "--out", str(tmp_path), "--cache", str(tmp_path / "cache")]) == 0
    report = json.loads((tmp_path / "irisnav_yolo.json").read_text())
    assert report["command"] == f"irisnav train-detector --smoke --out {tmp_path} --cache {tmp_path / 'cache'}"
    assert report["train"]["steps"] == 3 and report["train"]["export_max_abs_error"] < 1e-4
    assert report["size_bytes"] == (tmp_path / "irisnav_yolo.onnx").stat().st_size
    assert set(report["heldout"]) >= {"map50", "map50_95", "center_error_px", "crop_holds_iris"}
    assert "held-out synthetic: AP50" in capsys.readouterr().out
    assert Detector(tmp_path / "irisnav_yolo.onnx").imgsz == (64, 64)
