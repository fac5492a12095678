"""The training loop: AdamW, warmup + cosine learning rate over a step *or* wall-clock budget
(whichever ends first, so the schedule always completes), EMA weights, channels_last, 2 threads."""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from irisnav.training.data import Batch
from irisnav.training.loss import DetectionLoss
from irisnav.training.model import Detector, ModelSpec

log = logging.getLogger("irisnav.detect.training")


@dataclass(frozen=True)
class TrainConfig:
    imgsz: int = 320
    batch: int = 32
    steps: int = 100_000
    minutes: float = 30.0
    lr: float = 3e-3
    weight_decay: float = 0.05
    warmup_steps: int = 150
    final_lr_fraction: float = 0.02
    ema_decay: float = 0.999
    ema_ramp: float = 300.0  # the EMA decay ramps up over about this many steps
    threads: int = 2
    seed: int = 0
    log_every: int = 20
    freeze_bn: bool = False  # keep batch norms as they are (a model loaded from ONNX has them folded)
    spec: ModelSpec = field(default_factory=ModelSpec)


class EMA:
    """Exponential moving average of the model's weights (and BN statistics)."""

    def __init__(self, model: Detector, decay: float, ramp: float) -> None:
        self.model: Detector = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.decay, self.ramp, self.updates = decay, ramp, 0

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.updates += 1
        d = self.decay * (1.0 - math.exp(-self.updates / self.ramp))
        src = model.state_dict()
        for k, v in self.model.state_dict().items():
            if v.dtype.is_floating_point:
                v.mul_(d).add_(src[k].detach(), alpha=1.0 - d)
            else:
                v.copy_(src[k])


def param_groups(model: nn.Module, weight_decay: float) -> list[dict[str, object]]:
    """Weight decay on convolution weights only (not on batch-norm parameters or biases)."""
    decay: list[nn.Parameter] = []
    no_decay: list[nn.Parameter] = []
    for p in model.parameters():
        (decay if p.ndim == 4 else no_decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def lr_at(progress: float, step: int, cfg: TrainConfig) -> float:
    """Linear warmup over ``warmup_steps``, then cosine from ``lr`` to ``lr * final_lr_fraction``."""
    warm = min(1.0, (step + 1) / max(cfg.warmup_steps, 1))
    cos = cfg.final_lr_fraction + (1 - cfg.final_lr_fraction) * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))
    return cfg.lr * warm * cos


def to_tensors(b: Batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    x = torch.from_numpy(b.images).permute(0, 3, 1, 2).float().div_(255.0).contiguous(memory_format=torch.channels_last)
    return x, torch.from_numpy(b.cls), torch.from_numpy(b.boxes), torch.from_numpy(b.mask)


@dataclass
class TrainResult:
    model: Detector  # the EMA weights, eval mode
    steps: int
    images: int
    seconds: float
    history: list[dict[str, float]]


def train(cfg: TrainConfig, data: Iterator[Batch], model: Detector | None = None) -> TrainResult:
    """Train on ``data`` until ``cfg.steps`` or ``cfg.minutes`` run out; returns the EMA model."""
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    model = (model or Detector(cfg.spec)).to(memory_format=torch.channels_last).train()  # type: ignore[call-overload]
    if cfg.freeze_bn:
        for m in model.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.eval()
    ema = EMA(model, cfg.ema_decay, cfg.ema_ramp)
    opt = torch.optim.AdamW(param_groups(model, cfg.weight_decay), lr=cfg.lr, betas=(0.9, 0.99))
    criterion = DetectionLoss(model)
    budget = cfg.minutes * 60.0
    t0 = time.monotonic()
    history: list[dict[str, float]] = []
    window: list[dict[str, float]] = []
    step = 0
    while step < cfg.steps:
        elapsed = time.monotonic() - t0
        progress = max(step / cfg.steps, elapsed / budget)
        if progress >= 1.0:
            break
        lr = lr_at(progress, step, cfg)
        for g in opt.param_groups:
            g["lr"] = lr
        x, cls, boxes, mask = to_tensors(next(data))
        loss, parts = criterion(model(x), cls, boxes, mask, (cfg.imgsz, cfg.imgsz))
        if not torch.isfinite(loss):
            raise FloatingPointError(f"training loss became {float(loss)} at step {step}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        ema.update(model)
        step += 1
        window.append({"loss": loss.item(), **parts})
        if step % cfg.log_every == 0 or step == cfg.steps:
            elapsed = time.monotonic() - t0
            row = {k: float(np.mean([w[k] for w in window])) for k in window[0]}
            row.update(step=step, seconds=elapsed, lr=lr, images_per_s=step * cfg.batch / max(elapsed, 1e-9))
            history.append(row)
            window = []
            log.info("step %d  %.0f s  %.1f img/s  lr %.2e  loss %.4f (box %.4f cls %.4f dfl %.4f)", step, elapsed,
                     row["images_per_s"], lr, row["loss"], row["box"], row["cls"], row["dfl"])
    seconds = time.monotonic() - t0
    return TrainResult(model=ema.model.eval(), steps=step, images=step * cfg.batch, seconds=seconds, history=history)
