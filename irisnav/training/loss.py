"""Detection loss: task-aligned assignment (TOOD / YOLOv8), then BCE on class scores with IoU-aware
soft targets, CIoU and distribution-focal loss on the boxes of the assigned cells."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from irisnav.training.model import Detector, anchor_points


def box_iou(a: Tensor, b: Tensor, ciou: bool = False, eps: float = 1e-7) -> Tensor:
    """IoU (or complete IoU) of xyxy boxes broadcast over leading dims (... x 4) -> (...)."""
    (ax0, ay0, ax1, ay1), (bx0, by0, bx1, by1) = a.unbind(-1), b.unbind(-1)
    w1, h1 = ax1 - ax0, (ay1 - ay0).clamp(min=eps)
    w2, h2 = bx1 - bx0, (by1 - by0).clamp(min=eps)
    iw = (torch.min(ax1, bx1) - torch.max(ax0, bx0)).clamp(min=0)
    inter = iw * (torch.min(ay1, by1) - torch.max(ay0, by0)).clamp(min=0)
    union = w1 * h1 + w2 * h2 - inter + eps
    iou = inter / union
    if not ciou:
        return iou
    cw = torch.max(ax1, bx1) - torch.min(ax0, bx0)
    ch = torch.max(ay1, by1) - torch.min(ay0, by0)
    c2 = cw.pow(2) + ch.pow(2) + eps
    rho2 = ((bx0 + bx1 - ax0 - ax1).pow(2) + (by0 + by1 - ay0 - ay1).pow(2)) / 4
    v = (4 / math.pi**2) * (torch.atan(w2 / h2) - torch.atan(w1 / h1)).pow(2)
    with torch.no_grad():
        alpha = v / (v - iou + (1 + eps))
    return iou - (rho2 / c2 + v * alpha)


@dataclass(frozen=True)
class Assigned:
    boxes: Tensor  # B x N x 4, xyxy pixels, the assigned ground truth per cell
    scores: Tensor  # B x N x nc, soft class targets (0 for background)
    fg: Tensor  # B x N, bool


@torch.no_grad()
def assign(scores: Tensor, boxes: Tensor, points: Tensor, gt_cls: Tensor, gt_box: Tensor, gt_mask: Tensor,
           topk: int = 10, alpha: float = 0.5, beta: float = 6.0, eps: float = 1e-9,
           strides: Tensor | None = None) -> Assigned:
    """Task-aligned assignment. ``scores`` B x N x nc (sigmoid), ``boxes`` B x N x 4 predicted xyxy pixels,
    ``points`` N x 2 cell centres in pixels, ``gt_*`` B x M (class, xyxy box, valid).

    Candidates are the cells whose centre lies inside the box. With ``strides`` (N, each cell's stride), a
    box smaller than a cell is first grown about its centre to one cell: otherwise an iris of a few pixels
    (a 40 px iris in a 1080p frame is 7 px after the letterbox) can fall between the stride-8 centres and is
    never a positive, so the model can never learn it."""
    b, n, nc = scores.shape
    m = gt_box.shape[1]
    if m == 0:
        return Assigned(torch.zeros_like(boxes), torch.zeros_like(scores), torch.zeros(b, n, dtype=torch.bool))
    centre = (gt_box[..., :2] + gt_box[..., 2:]) / 2.0  # B x M x 2
    half = (gt_box[..., 2:] - gt_box[..., :2]) / 2.0
    half = half[:, :, None] if strides is None else torch.maximum(half[:, :, None], strides[None, None, :, None] / 2.0)
    inside = (half - (points[None, None] - centre[:, :, None]).abs()).amin(-1) > eps  # B x M x N
    valid = inside & gt_mask[:, :, None]
    cls_idx = gt_cls.long().clamp(0, nc - 1)
    cls_score = scores.transpose(1, 2).gather(1, cls_idx[:, :, None].expand(-1, -1, n))  # B x M x N
    overlaps = box_iou(gt_box[:, :, None], boxes[:, None], ciou=True).clamp(min=0) * valid
    align = cls_score.pow(alpha) * overlaps.pow(beta) * valid
    top = align.topk(min(topk, n), dim=-1).indices
    pos = torch.zeros_like(align).scatter_(-1, top, 1.0) * valid
    count = pos.sum(1)  # B x N
    if (count > 1).any():  # a cell claimed by several boxes goes to the one it overlaps most
        best = F.one_hot(overlaps.argmax(1), m).transpose(1, 2).to(pos.dtype)
        pos = torch.where((count > 1)[:, None], best, pos)
        count = pos.sum(1)
    fg = count > 0
    gt_idx = pos.argmax(1)  # B x N
    batch = torch.arange(b)[:, None]
    t_box = gt_box[batch, gt_idx]
    t_cls = cls_idx[batch, gt_idx]
    t_scores = F.one_hot(t_cls, nc).to(scores.dtype) * fg[..., None]
    align = align * pos
    norm = (align * overlaps.amax(-1, keepdim=True) / (align.amax(-1, keepdim=True) + eps)).amax(1)  # B x N
    return Assigned(t_box, t_scores * norm[..., None], fg)


class DetectionLoss:
    """Loss of :class:`Detector` outputs against padded targets; returns (total, parts for logging)."""

    def __init__(self, model: Detector, box_gain: float = 7.5, cls_gain: float = 0.5, dfl_gain: float = 1.5) -> None:
        self.model = model
        self.reg_max = model.spec.reg_max
        self.gains = (box_gain, cls_gain, dfl_gain)

    def __call__(self, levels: list[tuple[Tensor, Tensor]], gt_cls: Tensor, gt_box: Tensor,
                 gt_mask: Tensor, imgsz: tuple[int, int]) -> tuple[Tensor, dict[str, float]]:
        box_logits, cls_logits = self.model.flatten(levels)
        points, strides = anchor_points(imgsz, cls_logits.device)
        dist = self.model.distances(box_logits)  # B x N x 4 in stride units
        px = points * strides[:, None]
        s = strides[None, :, None]
        pred_box = torch.cat([px - dist[..., :2] * s, px + dist[..., 2:] * s], -1)
        scores = cls_logits.sigmoid()
        t = assign(scores.detach().float(), pred_box.detach(), px, gt_cls, gt_box, gt_mask, strides=strides)
        total_scores = t.scores.sum().clamp(min=1.0)
        loss_cls = F.binary_cross_entropy_with_logits(cls_logits, t.scores, reduction="sum") / total_scores
        if t.fg.any():
            weight = t.scores.sum(-1)[t.fg]
            iou = box_iou(pred_box[t.fg], t.boxes[t.fg], ciou=True)
            loss_box = ((1.0 - iou) * weight).sum() / total_scores
            target_ltrb = torch.cat([px[None] - t.boxes[..., :2], t.boxes[..., 2:] - px[None]], -1) / s
            target_ltrb = target_ltrb.clamp(0, self.reg_max - 1 - 0.01)[t.fg]
            loss_dfl = (dfl(box_logits[t.fg], target_ltrb) * weight[:, None]).sum() / total_scores / 4.0
        else:
            loss_box = loss_dfl = cls_logits.sum() * 0.0
        bg, cg, dg = self.gains
        total = bg * loss_box + cg * loss_cls + dg * loss_dfl
        parts = {"box": loss_box.item(), "cls": loss_cls.item(), "dfl": loss_dfl.item()}
        return total, parts


def dfl(logits: Tensor, target: Tensor) -> Tensor:
    """Distribution focal loss: K x 4 x reg_max logits, K x 4 continuous targets in bins -> K x 4."""
    left = target.long()
    w_left = left + 1 - target
    lf = F.cross_entropy(logits.flatten(0, 1), left.flatten(), reduction="none").view_as(target)
    rt = F.cross_entropy(logits.flatten(0, 1), (left + 1).flatten(), reduction="none").view_as(target)
    return lf * w_left + rt * (1 - w_left)
