"""Training data: rendered once to a uint8 memmap on disk (rendering inside the training loop would
starve the two cores), then cheap per-batch augmentation on top.

A *sample function* ``fn(rng, size_hint) -> (bgr image, [(cls, x0, y0, x1, y1), ...])`` makes one
frame (classes 0 = iris, 1 = sclera); :func:`synth_sample` is the synthetic-eye one. Each sample is
letterboxed to the training size exactly as the runtime letterboxes frames, so the model sees the
grey bars of wide frames.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from services.detect.core import PAD_VALUE, letterbox

log = logging.getLogger("irisnav.detect.training")

GtBox = tuple[int, float, float, float, float]
Sample = tuple[NDArray[np.uint8], list[GtBox]]
SampleFn = Callable[[np.random.Generator, int], Sample]
MAX_BOXES = 8


def synth_sample(rng: np.random.Generator, size_hint: int) -> Sample:
    """One randomized synthetic-eye training frame (services.sim's renderer; imported only when used)."""
    from irisnav.training.randomize import random_eye_frame

    img, boxes = random_eye_frame(rng, size_hint)
    # the renderer puts pixel centres at integers; boxes here have pixel i spanning [i, i+1) (as cv2.resize
    # and Ultralytics do), so shift by half a pixel
    return img, [(int(c), x0 + 0.5, y0 + 0.5, x1 + 0.5, y1 + 0.5) for c, x0, y0, x1, y1 in boxes]


def sample_rng(seed: int, index: int) -> np.random.Generator:
    """The generator for sample ``index`` of a set: independent of worker count and order."""
    return np.random.default_rng([seed, index])


def to_square(img: NDArray[np.uint8], boxes: list[GtBox], imgsz: int) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
    """Letterbox a frame to imgsz x imgsz and map its boxes (-> K x 5: cls, x0, y0, x1, y1)."""
    padded, lb = letterbox(img, (imgsz, imgsz))
    b = np.array(boxes, dtype=np.float32).reshape(-1, 5)
    b[:, 1:] = b[:, 1:] * lb.scale + np.array([lb.pad_x, lb.pad_y, lb.pad_x, lb.pad_y], np.float32)
    return padded, b


@dataclass
class DiskSet:
    """N letterboxed images (N x S x S x 3 uint8 BGR, memory-mapped) and their boxes."""

    images: NDArray[np.uint8]
    boxes: NDArray[np.float32]  # K x 6: image index, cls, x0, y0, x1, y1 (input pixels)
    starts: NDArray[np.int64]  # N + 1 offsets into boxes

    def __len__(self) -> int:
        return int(self.images.shape[0])

    def labels(self, i: int) -> NDArray[np.float32]:
        return self.boxes[self.starts[i]: self.starts[i + 1], 1:]

    def image(self, i: int) -> NDArray[np.uint8]:
        return np.asarray(self.images[i])


_WORKER_FN: SampleFn | None = None


def _init_worker(fn: SampleFn) -> None:
    global _WORKER_FN
    _WORKER_FN = fn
    cv2.setNumThreads(1)


def _render_one(job: tuple[int, int, int, int]) -> tuple[int, NDArray[np.uint8], NDArray[np.float32]]:
    seed, index, imgsz, size_hint = job
    assert _WORKER_FN is not None
    img, boxes = _WORKER_FN(sample_rng(seed, index), size_hint)
    sq, b = to_square(img, boxes, imgsz)
    return index, sq, b


def render_set(path: Path, n: int, imgsz: int, seed: int, fn: SampleFn = synth_sample, workers: int = 1,
               size_hint: int | None = None) -> DiskSet:
    """Render ``n`` samples into ``path`` (images.u8 memmap, boxes.npy, meta.json), or reuse a complete
    set rendered there before with the same parameters."""
    meta = {"n": n, "imgsz": imgsz, "seed": seed, "size_hint": size_hint or imgsz, "generator": fn.__qualname__}
    meta_file = path / "meta.json"
    if meta_file.exists() and json.loads(meta_file.read_text()) == {**meta, "complete": True}:
        log.info("reusing the training set in %s (%d images)", path, n)
        return load_set(path)
    path.mkdir(parents=True, exist_ok=True)
    meta_file.unlink(missing_ok=True)
    images = np.lib.format.open_memmap(path / "images.npy", mode="w+", dtype=np.uint8, shape=(n, imgsz, imgsz, 3))
    labels: list[NDArray[np.float32]] = [np.zeros((0, 5), np.float32)] * n
    jobs = [(seed, i, imgsz, size_hint or imgsz) for i in range(n)]
    t0 = time.monotonic()
    ctx = mp.get_context("fork")
    with ctx.Pool(workers, initializer=_init_worker, initargs=(fn,)) as pool:
        for done, (i, sq, b) in enumerate(pool.imap_unordered(_render_one, jobs, chunksize=16), 1):
            images[i] = sq
            labels[i] = b
            if done % 1000 == 0 or done == n:
                rate = done / max(time.monotonic() - t0, 1e-9)
                log.info("rendered %d/%d images (%.1f/s, %.0f s left)", done, n, rate, (n - done) / rate)
    images.flush()
    counts = np.array([len(b) for b in labels])
    index = np.repeat(np.arange(n), counts).astype(np.float32)[:, None]
    boxes = np.concatenate([index, np.concatenate(labels)], axis=1) if counts.sum() else np.zeros((0, 6), np.float32)
    np.save(path / "boxes.npy", boxes.astype(np.float32))
    meta_file.write_text(json.dumps({**meta, "complete": True}))
    return load_set(path)


def load_set(path: Path) -> DiskSet:
    images = np.load(path / "images.npy", mmap_mode="r")
    boxes = np.load(path / "boxes.npy")
    idx = boxes[:, 0].astype(np.int64)
    starts = np.searchsorted(idx, np.arange(images.shape[0] + 1)).astype(np.int64)
    return DiskSet(images=images, boxes=boxes, starts=starts)


# --------------------------------------------------------------------------- augmentation


@dataclass(frozen=True)
class Augment:
    """Per-sample augmentation ranges (on top of the renderer's own randomization)."""

    scale: tuple[float, float] = (0.75, 1.5)  # zoom, log-uniform
    shift: float = 0.25  # translation, fraction of the image
    flip: float = 0.5
    gain: float = 0.25  # per-channel colour gain +-
    gamma: tuple[float, float] = (0.6, 1.6)
    min_visible: float = 0.6  # drop a box cut by the border to less than this fraction of its area
    turn: float = 0.0  # probability of a quarter, half or three-quarter turn (a camera mounted another way round)


NO_AUGMENT = Augment(scale=(1.0, 1.0), shift=0.0, flip=0.0, gain=0.0, gamma=(1.0, 1.0))


def augment(img: NDArray[np.uint8], boxes: NDArray[np.float32], rng: np.random.Generator,
            aug: Augment) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
    """A randomly zoomed, shifted, flipped and recoloured copy of ``img`` and its K x 5 boxes."""
    size = img.shape[0]
    s = float(np.exp(rng.uniform(np.log(aug.scale[0]), np.log(aug.scale[1]))))
    tx, ty = rng.uniform(-aug.shift, aug.shift, 2) * size
    flip = rng.random() < aug.flip
    a = -s if flip else s
    # x' = a x + t in box coordinates (pixel i spans [i, i+1)); warpAffine works on pixel centres
    t = np.array([size / 2.0 * (1 - a) + tx, size / 2.0 * (1 - s) + ty])
    m = np.array([[a, 0.0, t[0] + 0.5 * (a - 1)], [0.0, s, t[1] + 0.5 * (s - 1)]], dtype=np.float32)
    out = img if np.allclose(m, [[1, 0, 0], [0, 1, 0]]) else np.asarray(cv2.warpAffine(
        img, m, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
        borderValue=(PAD_VALUE, PAD_VALUE, PAD_VALUE)), dtype=np.uint8)
    b = boxes.copy()
    if len(b):
        xs = b[:, [1, 3]] * a + t[0]
        ys = b[:, [2, 4]] * s + t[1]
        xs.sort(axis=1)
        area = (xs[:, 1] - xs[:, 0]) * (ys[:, 1] - ys[:, 0])
        xs, ys = np.clip(xs, 0, size), np.clip(ys, 0, size)
        kept = (xs[:, 1] - xs[:, 0]) * (ys[:, 1] - ys[:, 0])
        b[:, 1], b[:, 3], b[:, 2], b[:, 4] = xs[:, 0], xs[:, 1], ys[:, 0], ys[:, 1]
        b = b[(kept >= aug.min_visible * np.maximum(area, 1e-9)) & (kept > 4.0)]
    if aug.turn > 0.0 and rng.random() < aug.turn:
        out, b = quarter_turns(out, b, int(rng.integers(1, 4)))
    return _recolour(out, rng, aug), b


def quarter_turns(img: NDArray[np.uint8], boxes: NDArray[np.float32], k: int) -> tuple[NDArray[np.uint8],
                                                                                      NDArray[np.float32]]:
    """``img`` (square) turned ``k`` quarter turns counter-clockwise on screen (``np.rot90``) and its K x 5 boxes
    with it: axis-aligned boxes stay exact (a microscope's camera turned with the surgeon's side, an eye camera
    mounted upside down)."""
    size = img.shape[0]
    b = boxes.copy()
    for _ in range(k % 4):  # one turn: (x, y) -> (y, size - x)
        x0, y0, x1, y1 = b[:, 1].copy(), b[:, 2].copy(), b[:, 3].copy(), b[:, 4].copy()
        b[:, 1], b[:, 2], b[:, 3], b[:, 4] = y0, size - x1, y1, size - x0
    return np.ascontiguousarray(np.rot90(img, k)), b


def _recolour(img: NDArray[np.uint8], rng: np.random.Generator, aug: Augment) -> NDArray[np.uint8]:
    if aug.gain == 0.0 and aug.gamma == (1.0, 1.0):
        return img
    gains = 1.0 + rng.uniform(-aug.gain, aug.gain, 3)
    gamma = float(np.exp(rng.uniform(np.log(aug.gamma[0]), np.log(aug.gamma[1]))))
    lut = np.stack([np.clip(255.0 * (np.arange(256) / 255.0) ** gamma * g, 0, 255) for g in gains], 1)
    return np.ascontiguousarray(lut.astype(np.uint8)[img, np.arange(3)])


@dataclass
class Batch:
    images: NDArray[np.uint8]  # B x S x S x 3 RGB
    cls: NDArray[np.int64]  # B x MAX_BOXES
    boxes: NDArray[np.float32]  # B x MAX_BOXES x 4 xyxy
    mask: NDArray[np.bool_]  # B x MAX_BOXES


def make_batch(pairs: list[tuple[NDArray[np.uint8], NDArray[np.float32]]]) -> Batch:
    n = len(pairs)
    cls = np.zeros((n, MAX_BOXES), np.int64)
    boxes = np.zeros((n, MAX_BOXES, 4), np.float32)
    mask = np.zeros((n, MAX_BOXES), bool)
    for i, (_, b) in enumerate(pairs):
        b = b[:MAX_BOXES]
        cls[i, : len(b)] = b[:, 0].astype(np.int64)
        boxes[i, : len(b)] = b[:, 1:]
        mask[i, : len(b)] = True
    images = np.stack([img[:, :, ::-1] for img, _ in pairs])
    return Batch(images=images, cls=cls, boxes=boxes, mask=mask)


class SampleSet(Protocol):
    def __len__(self) -> int: ...

    def image(self, i: int) -> NDArray[np.uint8]: ...

    def labels(self, i: int) -> NDArray[np.float32]: ...


@dataclass
class JoinedSets:
    """Several rendered sets read as one (e.g. the synthetic set and the one made from real images)."""

    parts: list[DiskSet]

    def __len__(self) -> int:
        return sum(len(p) for p in self.parts)

    def _where(self, i: int) -> tuple[DiskSet, int]:
        for p in self.parts:
            if i < len(p):
                return p, i
            i -= len(p)
        raise IndexError(i)

    def image(self, i: int) -> NDArray[np.uint8]:
        part, j = self._where(i)
        return part.image(j)

    def labels(self, i: int) -> NDArray[np.float32]:
        part, j = self._where(i)
        return part.labels(j)


def batches(data: SampleSet, batch_size: int, rng: np.random.Generator, aug: Augment) -> Iterator[Batch]:
    """Endless shuffled, augmented batches."""
    while True:
        order = rng.permutation(len(data))
        for k in range(0, len(order) - batch_size + 1, batch_size):
            idx = np.sort(order[k: k + batch_size])
            yield make_batch([augment(data.image(int(i)), data.labels(int(i)), rng, aug) for i in idx])
