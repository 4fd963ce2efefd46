"""The detector's per-frame inference on ONNX Runtime: the same network as ``SpineDetector``, fewer microseconds.

``OnnxRuntimeDetector(model)`` writes the folded network of ``model`` (the layers that
``detector_inference.ChannelsLastDetector`` computes: BatchNorms folded into their convolutions) as
an ONNX graph of ``Conv``, ``Relu``, ``MaxPool``, ``Add`` and ``ConvTranspose`` nodes, built in memory
from the weights (no file, no exporter, nothing executed from a checkpoint), and runs it with ONNX
Runtime's CPU provider at its full graph optimization (fused Conv + Add + ReLU, blocked NCHWc layouts).

Why: one 128 x 128 frame costs about 1.9 ms in torch eager (``ChannelsLastDetector``) and about
0.85 ms here, 2 threads, this 2-core machine (measured 2026-12-17, medians of 300 calls; the env step
gains less, see ``benchmarks/speed/env_speed.py``). At batch 1 most of torch's time is per-operator
overhead and oneDNN reorders between layouts, which ONNX Runtime's fused, pre-packed graph avoids.

The logits agree with ``model(x)`` to float rounding (~1e-6; the test bound on ``P_c`` is 1e-3).
CPU and float32 only; ``forward`` takes and returns torch tensors, as ``SpineDetector.forward`` does,
so ``detector.predict`` and ``detector.peak`` work on it as on the model.

A session does not survive ``fork``: its thread pool's threads stay in the parent, and ONNX Runtime's
maintainers say to create sessions after a fork and never to run or destroy an inherited one
(microsoft/onnxruntime PR 31961: destroying one in the child can crash in ``pthread_join``). So in a
forked child (TorchRL's ``ParallelEnv(..., mp_start_method="fork")``, a ``multiprocessing`` fork) every
detector drops the session it inherited, which is kept, unused and undestroyed, until the child exits,
and builds its own on first use.

Examples:
    >>> import torch
    >>> from capo_rl.envs.imaging.detector import SpineDetector
    >>> net = SpineDetector(width=8).eval()
    >>> x = torch.rand(2, 1, 64, 96)
    >>> fast = OnnxRuntimeDetector(net, threads=1)
    >>> bool(torch.allclose(fast(x), net(x), atol=1e-5))
    True
    >>> fast(x.double())
    Traceback (most recent call last):
    ...
    ValueError: OnnxRuntimeDetector runs float32 on the CPU, got torch.float64 on cpu
"""

from __future__ import annotations

import os
import weakref

import numpy as np
import torch
from torch import nn

from capo_rl.envs.imaging.detector import SpineDetector, check_image
from capo_rl.envs.imaging.detector_inference import ChannelsLastDetector

__all__ = ["ONNX_OPSET", "OnnxRuntimeDetector", "onnx_graph"]

ONNX_OPSET = 17
"""ONNX operator set of the graph (every node used here has had its current form since opset 11)."""
ONNX_IR_VERSION = 8
"""ONNX IR version of the model (IR 8 goes with opset 17, ONNX 1.12; any ONNX Runtime >= 1.12 reads it)."""
_LIVE_DETECTORS: weakref.WeakSet = weakref.WeakSet()
"""Every ``OnnxRuntimeDetector`` of this process (for the fork handler below)."""
_INHERITED_SESSIONS: list = []
"""Sessions a forked child inherited: never run, never destroyed (their threads belong to the parent)."""


def _drop_inherited_sessions() -> None:
    """In a forked child: every detector builds a fresh session; the inherited ones are kept, unused."""
    for detector in list(_LIVE_DETECTORS):
        if detector._session is not None:
            _INHERITED_SESSIONS.append(detector._session)
            detector._session = None


if hasattr(os, "register_at_fork"):  # POSIX only; elsewhere no process forks
    os.register_at_fork(after_in_child=_drop_inherited_sessions)


def onnx_graph(fast: ChannelsLastDetector) -> bytes:
    """The serialized ONNX model of ``fast``'s network: input ``image`` ``(N, C, H, W)``, output ``logits``.

    Examples:
        >>> import onnx
        >>> from capo_rl.envs.imaging.detector import SpineDetector
        >>> proto = onnx.load_from_string(onnx_graph(ChannelsLastDetector(SpineDetector(width=8))))
        >>> sorted({n.op_type for n in proto.graph.node})
        ['Add', 'Conv', 'ConvTranspose', 'MaxPool', 'Relu']
    """
    from onnx import TensorProto, helper, numpy_helper

    nodes, weights = [], []
    count = iter(range(1 << 30))

    def tensor(name: str) -> str:
        weights.append(numpy_helper.from_array(getattr(fast, name).detach().contiguous().numpy(), name))
        return name

    def conv(x: str, layer: tuple, op: str = "Conv", out: str | None = None) -> str:
        w, b, stride, padding = layer
        out = out or f"t{next(count)}"
        nodes.append(helper.make_node(op, [x, tensor(w), tensor(b)], [out], strides=list(stride),
                                      pads=[*padding, *padding], kernel_shape=list(getattr(fast, w).shape[-2:])))
        return out

    def unary(op: str, *inputs: str, **attrs) -> str:
        out = f"t{next(count)}"
        nodes.append(helper.make_node(op, list(inputs), [out], **attrs))
        return out

    h = unary("Relu", conv("image", fast._stem))
    kernel, stride, padding = fast._pool
    h = unary("MaxPool", h, kernel_shape=[kernel] * 2, strides=[stride] * 2, pads=[padding] * 4)
    for conv1, conv2, down in fast._blocks:
        out = conv(unary("Relu", conv(h, conv1)), conv2)
        h = unary("Relu", unary("Add", out, h if down is None else conv(h, down)))
    for deconv in fast._deconvs:
        h = unary("Relu", conv(h, deconv, "ConvTranspose"))
    conv(h, fast._head, out="logits")
    image = helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", fast.in_channels, "H", "W"])
    result = helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["N", 1, "h", "w"])
    graph = helper.make_graph(nodes, "capo_rl_spine_detector", [image], [result], initializer=weights)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", ONNX_OPSET)],
                              producer_name="capo_rl")
    model.ir_version = ONNX_IR_VERSION
    return model.SerializeToString()


class OnnxRuntimeDetector(nn.Module):
    """A ``SpineDetector``'s folded network on ONNX Runtime (CPU, float32): what the env scores frames with.

    Args:
        model: the detector to copy (left untouched); any width, BatchNorms in eval mode.
        threads: ONNX Runtime's intra-op threads; default ``torch.get_num_threads()`` (so a worker that
            sets torch to one thread gets one here too).

    The weights are kept as buffers (``ChannelsLastDetector``'s), so the detector pickles without its
    session: a copy builds its own on first use.
    """

    def __init__(self, model: SpineDetector, threads: int | None = None) -> None:
        super().__init__()
        if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
            raise ValueError(f"threads={threads!r} must be a positive int or None")
        self.fast = ChannelsLastDetector(model)
        self.in_channels = self.fast.in_channels
        self.threads = threads
        self._session = None
        _LIVE_DETECTORS.add(self)
        self.eval()

    def session(self):
        """The ONNX Runtime session (built on first use, and again in a forked child)."""
        if self._session is None:
            import onnxruntime as ort

            options = ort.SessionOptions()
            options.intra_op_num_threads = self.threads or torch.get_num_threads()
            options.inter_op_num_threads = 1
            options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
            options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            self._session = ort.InferenceSession(onnx_graph(self.fast), options, providers=["CPUExecutionProvider"])
        return self._session

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_session"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        super().__setstate__(state)
        _LIVE_DETECTORS.add(self)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """Heatmap logits ``(N, 1, H / 4, W / 4)`` of float32 CPU images ``(N, in_channels, H, W)``."""
        check_image(image, self.in_channels)
        if image.dtype != torch.float32 or image.device.type != "cpu":
            raise ValueError(f"OnnxRuntimeDetector runs float32 on the CPU, got {image.dtype} on {image.device}")
        x = np.ascontiguousarray(image.detach().numpy())
        return torch.from_numpy(self.session().run(None, {"image": x})[0])
