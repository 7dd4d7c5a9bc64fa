"""Where a frozen backbone's forward pass runs: torch, ONNX Runtime or OpenVINO, at fp32 or bf16.

A :class:`Runtime` takes the preprocessed input (N, 3, H, W) float32 and the indices of the
builder's layers to return (:class:`localize.registry.Tap`), and gives back those layers'
outputs, float32 (:class:`localize.backbones.Backbone` brings them to the CPU). ``torch`` runs the module itself (on any device); ``onnxruntime``
and ``openvino`` (optional extras, CPU only) run a graph exported once from the same module,
with its own weights, and cached by the weights' digest and the layers it stops at
(``$DUS_CACHE_DIR/graphs``): each graph file is checked against the sha256 recorded beside it
and exported again when it does not match.

``precision``: ``fp32`` (the default) or ``bf16``, bfloat16 arithmetic (torch's CPU/CUDA
autocast, OpenVINO's inference precision hint): several times faster on CPUs with bf16
matrix units (Intel AMX, AVX512-BF16), no faster elsewhere. Its maps agree with fp32's to a
cosine above 0.9999 per window on the NAIP map (0.9999 per cell on average, 0.998 at worst;
``tests/test_runtimes.py``); it is only ever used when asked for. OpenVINO's own default on
such CPUs is bf16: fp32 is asked for here explicitly unless bf16 is chosen.
"""

from __future__ import annotations

import hashlib
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from geotiles.files import atomic_output, cache_dir

from .errors import RuntimeUnavailable
from .registry import PRECISIONS, RUNTIMES

#: How to install each exported runtime.
INSTALL = {"onnxruntime": "pip install onnxruntime onnx", "openvino": "pip install openvino onnx"}
#: The ONNX opset graphs are exported at.
OPSET = 17


class Runtime:
    """Runs a backbone's layers; see the module's docstring."""

    name = "torch"
    module: nn.Module  # the module it runs (or exported its graphs from)

    def __init__(self, precision: str = "fp32") -> None:
        if precision not in PRECISIONS:
            raise RuntimeUnavailable(f"unknown precision {precision!r}: use one of {', '.join(PRECISIONS)}")
        self.precision = precision

    def run(self, x: torch.Tensor, indices: tuple[int, ...]) -> dict[int, torch.Tensor]:
        raise NotImplementedError

    def describe(self) -> dict:
        return {"runtime": self.name, "precision": self.precision}


class TorchRuntime(Runtime):
    """The torch module itself, on its device; bf16 by autocast."""

    def __init__(self, module: nn.Module, device: torch.device, precision: str = "fp32") -> None:
        super().__init__(precision)
        self.module, self.device = module, device

    @torch.no_grad()
    def run(self, x: torch.Tensor, indices: tuple[int, ...]) -> dict[int, torch.Tensor]:
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.precision == "bf16"):
            out = self.module(x, indices)
        return {i: out[i].float() for i in indices}


class _Outputs(nn.Module):
    """A backbone module as a graph of fixed outputs (the layers ``indices``, in order)."""

    def __init__(self, module: nn.Module, indices: tuple[int, ...]) -> None:
        super().__init__()
        self.module, self.indices = module, indices

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.module(x, self.indices)
        return tuple(out[i] for i in self.indices)


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _import_quietly(name: str) -> None:
    """Import ``name`` with its warnings ignored, and ``openvino.runtime`` with it where installed: on its
    first import it sets a process-wide "always" filter for deprecation warnings (undone here on exit),
    and torch's exporter and OpenVINO's own modules import it."""
    import importlib

    with warnings.catch_warnings(record=True):  # recorded, not shown: its "always" filter beats any "ignore"
        importlib.import_module(name)
        try:
            importlib.import_module("openvino.runtime")
        except ImportError:
            pass


def exported_graph(module: nn.Module, tag: str, indices: tuple[int, ...]) -> Path:
    """The ONNX graph of ``module`` returning layers ``indices`` (batch, height and width
    dynamic), from the cache when its checksum holds, else exported (atomically) and recorded.
    ``tag`` names the backbone and its weights' digest."""
    path = cache_dir("graphs") / f"{tag}-{'_'.join(str(i) for i in indices)}.onnx"
    record = path.with_suffix(".sha256")
    if path.is_file() and record.is_file() and record.read_text().strip() == file_sha256(path):
        return path
    _import_quietly("onnx")
    dummy = torch.zeros(1, 3, 64, 64)
    with atomic_output(path) as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(_Outputs(module, indices).eval(), (dummy,), str(tmp), input_names=["x"],
                          output_names=[f"layer{i}" for i in indices], opset_version=OPSET, dynamo=False,
                          dynamic_axes={"x": {0: "n", 2: "h", 3: "w"}})
    with atomic_output(record) as tmp:
        tmp.write_text(file_sha256(path) + "\n")
    return path


class ExportedRuntime(Runtime):
    """A graph per set of layers, exported from ``module`` (on the CPU) and run by ONNX Runtime
    or OpenVINO with torch's number of threads."""

    def __init__(self, name: str, module: nn.Module, tag: str, precision: str = "fp32") -> None:
        super().__init__(precision)
        if name not in INSTALL:
            raise RuntimeUnavailable(f"unknown runtime {name!r}: use one of {', '.join(RUNTIMES)}")
        if name == "onnxruntime" and precision != "fp32":
            raise RuntimeUnavailable("ONNX Runtime's CPU build runs fp32 only: use --runtime openvino or torch "
                                     "for --precision bf16")
        try:
            _import_quietly(name)
            _import_quietly("onnx")
        except ImportError:
            raise RuntimeUnavailable(f"the {name} runtime is not installed: {INSTALL[name]} "
                                     "(or pip install .[fast])") from None
        self.name, self.module, self.tag = name, module, tag
        self._sessions: dict[tuple[int, ...], object] = {}

    def _session(self, indices: tuple[int, ...]):
        if indices not in self._sessions:
            self._sessions[indices] = self._open(str(exported_graph(self.module, self.tag, indices)))
        return self._sessions[indices]

    def _open(self, graph: str):
        """A function of the input (N, 3, H, W) float32 array giving the graph's outputs."""
        threads = torch.get_num_threads()
        if self.name == "onnxruntime":
            import onnxruntime as ort

            so = ort.SessionOptions()
            so.intra_op_num_threads = threads
            s = ort.InferenceSession(graph, so, providers=["CPUExecutionProvider"])
            return lambda x: s.run(None, {"x": x})
        import openvino as ov

        c = ov.Core().compile_model(graph, "CPU", {
            "INFERENCE_PRECISION_HINT": "bf16" if self.precision == "bf16" else "f32",
            "INFERENCE_NUM_THREADS": threads, "PERFORMANCE_HINT": "LATENCY"})
        return lambda x: list(c(x).values())

    def run(self, x: torch.Tensor, indices: tuple[int, ...]) -> dict[int, torch.Tensor]:
        out = self._session(indices)(np.ascontiguousarray(x.float().cpu().numpy()))
        return {i: torch.from_numpy(np.asarray(o, np.float32)) for i, o in zip(indices, out)}


def make_runtime(name: str, precision: str, module: nn.Module, device: torch.device, tag: str) -> Runtime:
    """The runtime ``name`` (one of :data:`RUNTIMES`) of ``module`` at ``precision``; ``tag`` names the
    backbone and its weights (the exported graphs' cache key)."""
    if name not in RUNTIMES:
        raise RuntimeUnavailable(f"unknown runtime {name!r}: use one of {', '.join(RUNTIMES)}")
    if name == "torch":
        return TorchRuntime(module, device, precision)
    if device.type != "cpu":
        raise RuntimeUnavailable(f"the {name} runtime runs on the CPU here: use --runtime torch for --device {device}")
    return ExportedRuntime(name, module, tag, precision)


def cpu_has_bf16() -> bool:
    """Whether this CPU has bf16 matrix units (Intel AMX or AVX512-BF16; read from /proc/cpuinfo,
    so False off Linux)."""
    try:
        flags = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def fastest_cpu_runtime() -> tuple[str, str]:
    """(runtime, precision) that run a backbone fastest on this machine's CPU: OpenVINO where it is
    installed, at bf16 where the CPU has bf16 units (:func:`cpu_has_bf16`), else torch fp32."""
    import importlib.util

    if importlib.util.find_spec("openvino") is None or importlib.util.find_spec("onnx") is None:
        return "torch", "fp32"
    return "openvino", "bf16" if cpu_has_bf16() else "fp32"
