"""A small anchor-free YOLOv8-style detector (torch; training only).

Built for one CPU thread at inference: a backbone of depthwise-separable residual blocks (large
depthwise kernels are cheap receptive field) with an SPPF at stride 32, a light PAN neck that adds
rather than concatenates, and a head per stride (8, 16, 32) predicting a distribution-focal (DFL)
ltrb box and sigmoid class scores per grid cell. ``forward`` returns raw per-level outputs for the loss;
:meth:`Detector.decode` turns them into the Ultralytics YOLOv8 layout ``[B, 4+nc, N]``
(cx, cy, w, h in input pixels + class probabilities), which is what gets exported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

STRIDES = (8, 16, 32)


@dataclass(frozen=True)
class ModelSpec:
    """Channel widths at strides 4, 8, 16, 32; blocks per stage (strides 8, 16, 32); neck/head width;
    ``reg_max`` DFL bins (the longest ltrb side is reg_max - 1 strides); ``kernel`` of the depthwise
    convolutions."""

    widths: tuple[int, int, int, int] = (24, 48, 96, 160)
    depths: tuple[int, int, int] = (2, 3, 2)
    neck: int = 48
    head_depth: int = 1
    reg_max: int = 8
    kernel: int = 5
    nc: int = 2


TINY = ModelSpec(widths=(8, 16, 16, 16), depths=(1, 1, 1), neck=16, head_depth=1, reg_max=4, kernel=3)


class Conv(nn.Module):
    """Convolution, batch norm, ReLU (onnxruntime fuses ReLU into the convolution; SiLU cost a quarter
    of the inference time)."""

    def __init__(self, c1: int, c2: int, k: int = 1, s: int = 1, groups: int = 1, pad: int | None = None) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c1, c2, k, s, k // 2 if pad is None else pad, groups=groups, bias=False)
        self.bn = nn.BatchNorm2d(c2, eps=1e-3, momentum=0.03)
        self.act = nn.ReLU(inplace=True)

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.bn(self.conv(x)))


def dwsep(c1: int, c2: int, k: int, s: int = 1) -> nn.Sequential:
    """Depthwise k x k (stride s) then pointwise c1 -> c2."""
    return nn.Sequential(Conv(c1, c1, k, s, groups=c1), Conv(c1, c2, 1))


class Block(nn.Module):
    """Residual depthwise-separable block: x + pw(dw(x))."""

    def __init__(self, c: int, k: int) -> None:
        super().__init__()
        self.body = dwsep(c, c, k)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.body(x)


def stage(c1: int, c2: int, n: int, k: int) -> nn.Sequential:
    """Downsample by 2 to c2 channels, then n residual blocks."""
    return nn.Sequential(dwsep(c1, c2, 3, 2), *(Block(c2, k) for _ in range(n)))


class SPPF(nn.Module):
    """Spatial pyramid pooling (fast): context over the whole image at stride 32."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.cv1 = Conv(c, c // 2, 1)
        self.cv2 = Conv(c // 2 * 4, c, 1)
        self.pool = nn.MaxPool2d(5, 1, 2)

    def forward(self, x: Tensor) -> Tensor:
        y = [self.cv1(x)]
        for _ in range(3):
            y.append(self.pool(y[-1]))
        return self.cv2(torch.cat(y, 1))


class Head(nn.Module):
    """One level's head: shared blocks, then separate 1x1 outputs for DFL box logits and class logits."""

    def __init__(self, c: int, depth: int, k: int, reg_max: int, nc: int, stride: int) -> None:
        super().__init__()
        self.body = nn.Sequential(*(Block(c, k) for _ in range(depth)))
        self.box = nn.Conv2d(c, 4 * reg_max, 1)
        self.cls = nn.Conv2d(c, nc, 1)
        assert self.box.bias is not None and self.cls.bias is not None
        nn.init.constant_(self.box.bias, 1.0)
        # prior: a few objects per 320 px image spread over this stride's cells (as Ultralytics' bias_init)
        nn.init.constant_(self.cls.bias, math.log(5.0 / nc / (320.0 / stride) ** 2))

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        f = self.body(x)
        return self.box(f), self.cls(f)


class Detector(nn.Module):
    bins: Tensor

    def __init__(self, spec: ModelSpec = ModelSpec()) -> None:
        super().__init__()
        self.spec = spec
        w, d, k, c = spec.widths, spec.depths, spec.kernel, spec.neck
        # a 4x4 stride-4 "patchify" stem: a 3x3 stride-2 conv on the full-size input cost 4x more here
        self.stem = nn.Sequential(Conv(3, w[0], 4, 4, pad=0), Block(w[0], k))
        self.s8 = stage(w[0], w[1], d[0], k)
        self.s16 = stage(w[1], w[2], d[1], k)
        self.s32 = nn.Sequential(stage(w[2], w[3], d[2], k), SPPF(w[3]))
        self.lat = nn.ModuleList(Conv(ci, c, 1) for ci in w[1:])
        self.up = nn.Upsample(scale_factor=2.0, mode="nearest")
        self.top = nn.ModuleList(Block(c, k) for _ in range(2))
        self.down = nn.ModuleList(Conv(c, c, 3, 2, groups=c) for _ in range(2))
        self.bottom = nn.ModuleList(Block(c, k) for _ in range(2))
        self.heads = nn.ModuleList(Head(c, spec.head_depth, k, spec.reg_max, spec.nc, s) for s in STRIDES)
        self.register_buffer("bins", torch.arange(spec.reg_max, dtype=torch.float32), persistent=False)

    def forward(self, x: Tensor) -> list[tuple[Tensor, Tensor]]:
        """Per level (stride 8, 16, 32): (B x 4*reg_max x H x W box logits, B x nc x H x W class logits)."""
        p3 = self.s8(self.stem(x))
        p4 = self.s16(p3)
        p5 = self.s32(p4)
        l3, l4, l5 = (lat(p) for lat, p in zip(self.lat, (p3, p4, p5), strict=True))
        t4 = self.top[0](l4 + self.up(l5))
        n3 = self.top[1](l3 + self.up(t4))
        n4 = self.bottom[0](t4 + self.down[0](n3))
        n5 = self.bottom[1](l5 + self.down[1](n4))
        return [head(f) for head, f in zip(self.heads, (n3, n4, n5), strict=True)]

    def flatten(self, levels: list[tuple[Tensor, Tensor]]) -> tuple[Tensor, Tensor]:
        """-> (B x N x 4 x reg_max box logits, B x N x nc class logits), levels concatenated row-major."""
        b = levels[0][0].shape[0]
        box = torch.cat([bx.flatten(2) for bx, _ in levels], 2).transpose(1, 2)
        cls = torch.cat([c.flatten(2) for _, c in levels], 2).transpose(1, 2)
        return box.reshape(b, -1, 4, self.spec.reg_max), cls

    def distances(self, box_logits: Tensor) -> Tensor:
        """DFL expectation: B x N x 4 x reg_max logits -> B x N x 4 ltrb distances in stride units
        (a multiply-and-sum: onnxruntime ran the equivalent MatMul 10x slower)."""
        return (box_logits.softmax(-1) * self.bins).sum(-1)

    def decode(self, levels: list[tuple[Tensor, Tensor]], imgsz: tuple[int, int]) -> Tensor:
        """The YOLOv8 layout: B x (4+nc) x N, cx cy w h in input pixels then sigmoid class scores."""
        box_logits, cls = self.flatten(levels)
        points, strides = anchor_points(imgsz, box_logits.device)
        ltrb = self.distances(box_logits) * strides[None, :, None]
        xy = points[None] * strides[None, :, None]
        lt, rb = ltrb[..., :2], ltrb[..., 2:]
        cxcy = xy + (rb - lt) / 2.0
        wh = lt + rb
        return torch.cat([cxcy, wh, cls.sigmoid()], -1).transpose(1, 2)


def anchor_points(imgsz: tuple[int, int], device: torch.device | None = None) -> tuple[Tensor, Tensor]:
    """Cell centres in stride units (N x 2, x then y) and each cell's stride (N), for an H x W input."""
    h, w = imgsz
    pts, strides = [], []
    for s in STRIDES:
        ys, xs = torch.meshgrid(torch.arange(h // s, device=device, dtype=torch.float32) + 0.5,
                                torch.arange(w // s, device=device, dtype=torch.float32) + 0.5, indexing="ij")
        pts.append(torch.stack([xs, ys], -1).reshape(-1, 2))
        strides.append(torch.full((xs.numel(),), float(s), device=device))
    return torch.cat(pts), torch.cat(strides)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
