"""ONNX export of the skeleton CNN and an ONNX Runtime session with the same call shape as the torch model.

The exported graph has one input ``x`` (1, C_in, H, W) float32 and one output ``heatmaps`` (1, 7, H, W);
the checkpoint's metadata (architecture config, input size, channel order) is copied into the ONNX
``metadata_props`` so the runtime can check inputs without the checkpoint.
"""

from __future__ import annotations

import io
import json
import logging
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.errors import ModelError, ValidationError
from companion.perception.checkpoint import Checkpoint, load_checkpoint
from companion.perception.model import SkeletonCNNConfig

log = logging.getLogger(__name__)

OPSET = 17


def export_bytes(ck: Checkpoint) -> bytes:
    """The checkpoint's model as a serialized ONNX graph (batch 1, the model's input size)."""
    import onnx
    import torch

    cfg = ck.config
    model = ck.model.eval()
    x = torch.zeros(1, cfg.in_channels, cfg.input_height_px, cfg.input_width_px)
    buf = io.BytesIO()
    # The legacy TorchScript exporter: the torch.export-based one needs onnxscript (not a dependency).
    with torch.inference_mode(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            model,
            (x,),
            buf,
            input_names=["x"],
            output_names=["heatmaps"],
            opset_version=OPSET,
            dynamo=False,
            do_constant_folding=True,
        )
    proto = onnx.load_from_string(buf.getvalue())
    meta = {
        "model_config": json.dumps(cfg.to_dict()),
        "checkpoint_metadata": json.dumps(ck.metadata),
        "source_checkpoint": str(ck.path),
    }
    for k, v in meta.items():
        p = proto.metadata_props.add()
        p.key, p.value = k, v
    return bytes(proto.SerializeToString())


def export_onnx(model_path: Path | str, out_path: Path | str) -> Path:
    """Write ``out_path`` (.onnx) from a checkpoint; returns the path."""
    ck = load_checkpoint(model_path)
    data = export_bytes(ck)
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(data)
    return out


class OnnxSkeletonModel:
    """ONNX Runtime session: ``run(x (1, C_in, H, W) float32) -> (1, 7, H, W) float32``."""

    def __init__(self, source: Path | str | bytes, threads: int = 2) -> None:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = max(1, int(threads))
        opts.inter_op_num_threads = 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        # No busy-waiting between runs: the app shares 2 cores with the estimator and the other backend.
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        name = "<bytes>" if isinstance(source, bytes) else str(source)
        if not isinstance(source, bytes):
            if not Path(source).is_file():
                raise ModelError(f"{source}: ONNX file does not exist")
            source = str(source)
        try:
            self.session = ort.InferenceSession(source, sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types
            raise ModelError(f"{name}: not a loadable ONNX model ({str(exc).splitlines()[0][:200]})") from exc
        meta = self.session.get_modelmeta().custom_metadata_map
        if "model_config" not in meta:
            raise ModelError(
                f"{name}: ONNX file has no turbine-loc model_config metadata (export it with `companion export-onnx`)"
            )
        self.config = SkeletonCNNConfig.from_dict(json.loads(meta["model_config"]))
        self.metadata: dict[str, Any] = json.loads(meta.get("checkpoint_metadata", "{}"))
        self.input_name = self.session.get_inputs()[0].name

    def run(self, x: NDArray[np.float32]) -> NDArray[np.float32]:
        c = self.config
        want = (1, c.in_channels, c.input_height_px, c.input_width_px)
        if x.dtype != np.float32:
            raise ValidationError(f"ONNX model input must be float32, got {x.dtype}")
        if tuple(x.shape) != want:
            raise ValidationError(f"ONNX model input must have shape {want}, got {tuple(x.shape)}")
        out = self.session.run(None, {self.input_name: np.ascontiguousarray(x)})[0]
        return np.asarray(out, dtype=np.float32)


def check_agreement(model_path: Path | str, onnx_path: Path | str | bytes, seed: int = 0, tol: float = 1e-4) -> float:
    """Max abs difference torch vs ONNX Runtime on a random input; :class:`ModelError` above ``tol``."""
    import torch

    ck = load_checkpoint(model_path)
    c = ck.config
    x = np.random.default_rng(seed).random((1, c.in_channels, c.input_height_px, c.input_width_px), dtype=np.float32)
    with torch.inference_mode():
        ref = ck.model(torch.from_numpy(x)).numpy()
    got = OnnxSkeletonModel(onnx_path).run(x)
    diff = float(np.abs(ref - got).max())
    if diff > tol:
        raise ModelError(f"ONNX output differs from torch by {diff:.2e} (> {tol:g})")
    return diff
