"""Runtime inference for the app: frame + prior heatmaps -> skeleton heatmaps (batch 1).

``SkeletonNet`` is not thread-safe; the app owns one per worker thread. Typical use::

    net = SkeletonNet("models/skeleton_cnn_v4.pt", Backend.ONNX, threads=2)
    W, H = net.input_size
    heat = net.infer(rgb_uint8, prior)   # (H0, W0, 3) uint8 frame, (7, H, W) float32 prior -> (7, H, W)
"""

from __future__ import annotations

import logging
from enum import Enum
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.core.heatmaps import N_CHANNELS
from companion.errors import ModelError, ValidationError
from companion.perception.model import SkeletonCNNConfig

log = logging.getLogger(__name__)


class Backend(Enum):
    """Which runtime executes the network."""

    TORCH = "torch"
    ONNX = "onnx"


class SkeletonNet:
    """The skeleton CNN ready to run.

    Args:
        model_path: a checkpoint (``.pt``) or, for :attr:`Backend.ONNX`, a ``.pt`` (exported at its first use and
            cached by its hash, ``onnx_backend.export_bytes_cached``) or an ``.onnx`` written by
            ``companion export-onnx``.
        backend: :class:`Backend`.
        threads: intra-op threads of the runtime (>= 1).
    Raises:
        ModelError: missing or wrong model file.
    """

    def __init__(self, model_path: Path | str, backend: Backend = Backend.TORCH, threads: int = 2) -> None:
        if threads < 1:
            raise ValidationError(f"threads must be >= 1, got {threads}")
        path = Path(model_path)
        self.backend = backend
        self.threads = int(threads)
        self._torch_model = None
        self._onnx = None
        if backend is Backend.TORCH:
            import torch

            from companion.perception.checkpoint import load_checkpoint

            if path.suffix == ".onnx":
                raise ModelError(f"{path}: the torch backend needs a .pt checkpoint, not an ONNX file")
            torch.set_num_threads(self.threads)
            ck = load_checkpoint(path)
            self._torch_model = ck.model.eval()
            self.config: SkeletonCNNConfig = ck.config
        elif backend is Backend.ONNX:
            from companion.perception.onnx_backend import OnnxSkeletonModel, export_bytes_cached

            if path.suffix == ".onnx":
                self._onnx = OnnxSkeletonModel(path, self.threads)
            else:  # exported once per checkpoint, then read from the user's cache (onnx_backend.cache_dir)
                self._onnx = OnnxSkeletonModel(export_bytes_cached(path), self.threads)
            self.config = self._onnx.config
        else:  # pragma: no cover - enum exhausted
            raise ValidationError(f"unknown backend {backend!r}")
        self.path = path

    @property
    def input_size(self) -> tuple[int, int]:
        """(W, H) the network runs at; priors must have this size."""
        return self.config.input_width_px, self.config.input_height_px

    @property
    def uses_prior(self) -> bool:
        return self.config.use_prior

    def prepare(self, rgb_uint8: NDArray[np.uint8], prior: NDArray[np.float32] | None) -> NDArray[np.float32]:
        """Network input (1, C_in, H, W) float32 from a frame of any size and a (7, H, W) prior."""
        W, H = self.input_size
        if (
            not isinstance(rgb_uint8, np.ndarray)
            or rgb_uint8.dtype != np.uint8
            or rgb_uint8.ndim != 3
            or rgb_uint8.shape[2] != 3
        ):
            raise ValidationError(
                f"frame must be a uint8 array (H, W, 3), got {getattr(rgb_uint8, 'dtype', type(rgb_uint8))} "
                f"{getattr(rgb_uint8, 'shape', '')}"
            )
        h0, w0 = rgb_uint8.shape[:2]
        if (w0, h0) != (W, H):
            rgb_uint8 = cv2.resize(rgb_uint8, (W, H), interpolation=cv2.INTER_AREA if w0 > W else cv2.INTER_LINEAR)
        img = rgb_uint8.astype(np.float32).transpose(2, 0, 1) * np.float32(1.0 / 255.0)
        if not self.config.use_prior:
            return img[None]
        if prior is None:
            raise ValidationError("this model needs prior heatmaps (7, H, W); got None")
        if not isinstance(prior, np.ndarray) or prior.dtype != np.float32 or prior.shape != (N_CHANNELS, H, W):
            raise ValidationError(
                f"prior must be float32 ({N_CHANNELS}, {H}, {W}), got {getattr(prior, 'dtype', type(prior))} "
                f"{getattr(prior, 'shape', '')}"
            )
        if not np.all(np.isfinite(prior)):
            raise ValidationError("prior heatmaps must be finite")
        return np.concatenate([img, prior], axis=0)[None]

    def infer(self, rgb_uint8: NDArray[np.uint8], prior: NDArray[np.float32] | None) -> NDArray[np.float32]:
        """Heatmaps (7, H, W) float32 in 0..1 at :attr:`input_size` for one frame (resized to it)."""
        x = self.prepare(rgb_uint8, prior)
        return self.run_prepared(x)

    def run_prepared(self, x: NDArray[np.float32]) -> NDArray[np.float32]:
        """Run on an already prepared input (1, C_in, H, W)."""
        if self._torch_model is not None:
            import torch

            with torch.inference_mode():
                out = self._torch_model(torch.from_numpy(x)).numpy()[0]
        else:
            assert self._onnx is not None
            out = self._onnx.run(x)[0]
        return np.ascontiguousarray(out, dtype=np.float32)
