"""Start training from an exported model: load an ``irisnav_yolo.onnx``'s weights back into the torch
:class:`Detector` of the same spec (training only).

The export folds every batch norm into its convolution, so the ONNX holds one weight and bias per
convolution. Each torch convolution is found in the exported graph by exporting a copy whose
convolution ``k`` carries the marker value ``k + 1`` (batch norms set to identity, which folds to
nothing); the graph's node order is fixed by the spec, so the same node of the model to load is that
convolution. The loaded model computes what the ONNX computes (checked by :func:`max_load_error`); its
batch norms are identity and must stay frozen while fine-tuning (``TrainConfig.freeze_bn``).
"""

from __future__ import annotations

import tempfile
import warnings
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import numpy_helper
from torch import nn

from irisnav.training.model import Detector


def _convs(model: nn.Module) -> list[tuple[nn.Conv2d, nn.BatchNorm2d | None]]:
    """Every Conv2d with the BatchNorm2d that follows it in the same wrapper (or None)."""
    out: list[tuple[nn.Conv2d, nn.BatchNorm2d | None]] = []
    for m in model.modules():
        conv, bn = getattr(m, "conv", None), getattr(m, "bn", None)
        if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
            out.append((conv, bn))
    wrapped = {id(c) for c, _ in out}
    out += [(m, None) for m in model.modules() if isinstance(m, nn.Conv2d) and id(m) not in wrapped]
    return out


def _identity_bn(bn: nn.BatchNorm2d, bias: torch.Tensor | None = None) -> None:
    with torch.no_grad():
        bn.weight.fill_(1.0)
        bn.bias.copy_(bias if bias is not None else torch.zeros_like(bn.bias))
        assert bn.running_mean is not None and bn.running_var is not None
        bn.running_mean.zero_()
        bn.running_var.fill_(1.0 - bn.eps)  # (x - 0) / sqrt(var + eps) == x


def _conv_weights(path: Path) -> list[tuple[np.ndarray, np.ndarray | None]]:
    """(weight, bias) of each Conv node of an ONNX graph, in node order."""
    proto = onnx.load(str(path))
    inits = {i.name: numpy_helper.to_array(i) for i in proto.graph.initializer}
    for node in proto.graph.node:  # small tensors may be Constant nodes rather than initializers
        if node.op_type == "Constant":
            for attr in node.attribute:
                if attr.name == "value":
                    inits[node.output[0]] = numpy_helper.to_array(attr.t)
    alias = {n.output[0]: n.input[0] for n in proto.graph.node if n.op_type == "Identity"}  # deduplicated tensors

    def tensor(name: str) -> np.ndarray:
        while name not in inits and name in alias:
            name = alias[name]
        return inits[name]

    return [(tensor(n.input[1]), tensor(n.input[2]) if len(n.input) > 2 else None)
            for n in proto.graph.node if n.op_type == "Conv"]


def _node_order(model: Detector, imgsz: int) -> list[int]:
    """For each Conv node of the exported graph (in order), the index of its torch convolution."""
    from irisnav.training.export import Exported

    probe = Detector(model.spec).eval()
    convs = _convs(probe)
    with torch.no_grad():
        for k, (conv, bn) in enumerate(convs):
            conv.weight.fill_(float(k + 1))
            if conv.bias is not None:
                conv.bias.zero_()
            if bn is not None:
                _identity_bn(bn)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "probe.onnx"
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")
            torch.onnx.export(Exported(probe, (imgsz, imgsz)).eval(), (torch.zeros(1, 3, imgsz, imgsz),), str(path),
                              input_names=["images"], output_names=["output0"], opset_version=17,
                              do_constant_folding=True, dynamo=False)
        order = []
        for w, _ in _conv_weights(path):
            vals = np.unique(np.round(w, 3))
            if len(vals) != 1 or not 1 <= vals[0] <= len(convs):
                raise ValueError("cannot match the exported convolutions to the model's (unexpected graph)")
            order.append(int(vals[0]) - 1)
    return order


def load_onnx_weights(model: Detector, path: Path, imgsz: int) -> Detector:
    """Copy the weights of exported model ``path`` into ``model`` (same spec); returns ``model``.

    ValueError if the graph does not match the spec."""
    weights = _conv_weights(path)
    order = _node_order(model, imgsz)
    convs = _convs(model)
    if len(weights) != len(order) or sorted(order) != list(range(len(convs))):
        raise ValueError(f"{path}: {len(weights)} convolutions, the model spec has {len(convs)}")
    with torch.no_grad():
        for (w, b), k in zip(weights, order, strict=True):
            conv, bn = convs[k]
            if tuple(conv.weight.shape) != w.shape:
                raise ValueError(f"{path}: convolution {k} has shape {w.shape}, the spec {tuple(conv.weight.shape)}")
            conv.weight.copy_(torch.from_numpy(np.array(w)))
            bias = torch.from_numpy(np.array(b)) if b is not None else torch.zeros(w.shape[0])
            if bn is not None:
                _identity_bn(bn, bias)
            elif conv.bias is not None:
                conv.bias.copy_(bias)
    return model


def max_load_error(model: Detector, path: Path, imgsz: int) -> float:
    """Largest absolute difference between ``model`` and the ONNX ``path`` on a random input."""
    import onnxruntime as ort

    from irisnav.training.export import Exported

    x = np.random.default_rng(0).random((1, 3, imgsz, imgsz), dtype=np.float32)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    ref = sess.run(None, {sess.get_inputs()[0].name: x})[0]
    with torch.no_grad():
        got = Exported(model.eval(), (imgsz, imgsz))(torch.from_numpy(x)).numpy()
    return float(np.abs(ref - got).max())
