"""Export to ONNX in the Ultralytics YOLOv8 detect layout, decode inside the graph, with the metadata
the runtime (and Ultralytics tools) read: names, imgsz, stride, task, layout."""

from __future__ import annotations

import logging
import warnings
from pathlib import Path

import numpy as np
import onnx
import torch
from torch import Tensor, nn

from irisnav.training.model import STRIDES, Detector

log = logging.getLogger("irisnav.detect.training")

NAMES = {0: "iris", 1: "sclera"}
OPSET = 17


class Exported(nn.Module):
    """images (1 x 3 x H x W RGB in [0, 1]) -> output0 (1 x (4+nc) x N): cx, cy, w, h px, class scores."""

    def __init__(self, model: Detector, imgsz: tuple[int, int]) -> None:
        super().__init__()
        self.model, self.imgsz = model, imgsz

    def forward(self, images: Tensor) -> Tensor:
        return self.model.decode(self.model(images), self.imgsz)


def metadata(imgsz: int, extra: dict[str, str] | None = None) -> dict[str, str]:
    return {
        "description": "irisnav iris/sclera detector (trained on synthetic eyes)",
        "author": "irisnav",
        "task": "detect",
        "layout": "yolov8",
        "names": repr(NAMES),
        "imgsz": repr([imgsz, imgsz]),
        "stride": str(max(STRIDES)),
        "batch": "1",
        "channels": "3",
        **(extra or {}),
    }


def export_onnx(model: Detector, path: Path, imgsz: int, extra_metadata: dict[str, str] | None = None) -> Path:
    """Write ``model`` (eval mode, float32) to ``path``; returns the path."""
    net = Exported(copy_for_export(model), (imgsz, imgsz)).eval()
    path.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(net, (torch.zeros(1, 3, imgsz, imgsz),), str(path), input_names=["images"],
                          output_names=["output0"], opset_version=OPSET, do_constant_folding=True, dynamo=False)
    proto = onnx.load(str(path))
    for k, v in metadata(imgsz, extra_metadata).items():
        proto.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))
    onnx.checker.check_model(proto)
    onnx.save(proto, str(path))
    log.info("exported %s (%.2f MB)", path, path.stat().st_size / 1e6)
    return path


def copy_for_export(model: Detector) -> Detector:
    """A contiguous-memory, eval-mode float32 copy (channels_last weights export fine but cost nothing to undo)."""
    clone = Detector(model.spec)
    clone.load_state_dict({k: v.contiguous() for k, v in model.state_dict().items()})
    return clone.eval()


def max_export_error(model: Detector, path: Path, imgsz: int, seed: int = 0) -> float:
    """Largest absolute difference between torch and onnxruntime outputs on a random input."""
    import onnxruntime as ort

    x = np.random.default_rng(seed).random((1, 3, imgsz, imgsz), dtype=np.float32)
    with torch.no_grad():
        ref = Exported(copy_for_export(model), (imgsz, imgsz))(torch.from_numpy(x)).numpy()
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = sess.run(None, {"images": x})[0]
    return float(np.abs(got - ref).max())
