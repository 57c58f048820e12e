"""ONNX export of the skeleton CNN and an ONNX Runtime session with the same call shape as the torch model.

The exported graph has one input ``x`` (1, C_in, H, W) float32 and one output ``heatmaps`` (1, 7, H, W);
the checkpoint's metadata (architecture config, input size, channel order) is copied into the ONNX
``metadata_props`` so the runtime can check inputs without the checkpoint.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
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
#: exported graphs kept in the cache (the newest)
CACHE_KEEP = 16


def export_bytes(ck: Checkpoint, export_key: str | None = None) -> bytes:
    """The checkpoint's model as a serialized ONNX graph (batch 1, the model's input size); ``export_key`` (the
    cache's, :func:`export_bytes_cached`) goes into its metadata."""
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
    if export_key is not None:
        meta["export_key"] = export_key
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


def cache_dir() -> Path:
    """Where exported graphs are kept: ``$TURBINE_LOC_CACHE_DIR``, else ``$XDG_CACHE_HOME/turbine-loc/onnx``, else
    ``~/.cache/turbine-loc/onnx`` (the systemd unit's HOME is its StateDirectory, which it may write)."""
    env = os.environ.get("TURBINE_LOC_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "turbine-loc" / "onnx"


def _export_key(model_path: Path) -> str:
    """The checkpoint's SHA-256 with what else shapes the exported graph (opset, exporter versions)."""
    from importlib.metadata import PackageNotFoundError, version

    h = hashlib.sha256(model_path.read_bytes())
    for pkg in ("torch", "onnx"):
        try:
            h.update(f"{pkg}={version(pkg)};".encode())
        except PackageNotFoundError:  # pragma: no cover - both are dependencies of the export
            h.update(f"{pkg}=?;".encode())
    h.update(f"opset={OPSET}".encode())
    return h.hexdigest()[:32]


def export_bytes_cached(model_path: Path | str, directory: Path | None = None) -> bytes:
    """:func:`export_bytes` of a checkpoint, kept in :func:`cache_dir` keyed by the checkpoint's hash: the export
    (torch's tracer, 12-15 s on 2 busy cores) runs once per checkpoint and exporter version, not at every start.
    A cached graph is used only if it parses and names this checkpoint's hash; anything else (no cache, an
    unwritable directory, a damaged file) falls back to exporting, so the result is always the export's bytes."""
    path = Path(model_path)
    try:
        key = _export_key(path)
    except OSError:  # unreadable: let the checkpoint loader say why
        return export_bytes(load_checkpoint(path))
    d = cache_dir() if directory is None else directory
    cached = d / f"{path.stem}-{key}.onnx"
    try:
        data = cached.read_bytes()
        if _names_key(data, key):
            log.debug("ONNX graph of %s from the cache %s", path, cached)
            return data
        log.info("ONNX cache %s does not match %s: exporting again", cached, path)
    except OSError:
        pass
    data = export_bytes(load_checkpoint(path), export_key=key)
    try:
        d.mkdir(parents=True, exist_ok=True)
        tmp = cached.with_suffix(f".tmp{os.getpid()}")
        tmp.write_bytes(data)
        os.replace(tmp, cached)  # atomic: a concurrent start reads the old file or the whole new one
        log.info("ONNX graph of %s exported and cached in %s", path, cached)
        _prune(d, keep=CACHE_KEEP)
    except OSError as exc:
        log.info("ONNX graph of %s exported (not cached: %s)", path, exc)
    return data


def _prune(directory: Path, keep: int) -> None:
    """Only the ``keep`` newest graphs stay (each checkpoint trained or tested adds one)."""
    files = sorted(directory.glob("*.onnx"), key=lambda f: f.stat().st_mtime, reverse=True)
    for f in files[keep:]:
        f.unlink(missing_ok=True)


def _names_key(data: bytes, key: str) -> bool:
    import onnx

    try:
        proto = onnx.load_from_string(data)
    except Exception:  # a truncated or foreign file: export again
        return False
    return any(p.key == "export_key" and p.value == key for p in proto.metadata_props)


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
