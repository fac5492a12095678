"""The detector's training code that needs torch (the `[train]` extra): box IoU and the task-aligned assignment,
a few-step smoke train whose ONNX export the runtime reads back, the train-detector CLI end to end, and the warm
start from an exported model. Not part of `make test` (torch is for training only, never a test dependency of
the pipeline): `make test-train` installs the extra and runs these."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from irisnav.training.data import NO_AUGMENT, batches, render_set
from services.detect.config import SHIPPED_MODEL
from services.detect.core import Detector
from tests.test_detect_training import toy_sample


def test_warm_start_reproduces_the_shipped_model() -> None:
    from irisnav.training.model import Detector, ModelSpec
    from irisnav.training.warmstart import load_onnx_weights, max_load_error

    model = load_onnx_weights(Detector(ModelSpec()), SHIPPED_MODEL, 320)
    assert max_load_error(model, SHIPPED_MODEL, 320) < 1e-2  # px / score units; a wrong mapping is off by 10s


def test_warm_start_refuses_a_model_of_another_spec() -> None:
    from irisnav.training.model import TINY, Detector
    from irisnav.training.warmstart import load_onnx_weights

    with pytest.raises(ValueError, match="convolution"):
        load_onnx_weights(Detector(TINY), SHIPPED_MODEL, 320)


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
