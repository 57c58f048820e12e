"""Skeleton CNN checkpoints: plain dicts of tensors + JSON metadata, read with ``weights_only=True``.

Layout (``torch.save`` of a dict)::

    {"format": "turbine_loc.skeleton_cnn", "format_version": 1,
     "model_config": {...SkeletonCNNConfig.to_dict()...},
     "state_dict": {name: tensor},
     "metadata_json": "{...}",          # input size, channel order, data, metrics, git revision, ...
     "training_state": {...} | absent}  # optimizer state, epoch, best loss (training checkpoints only)

Nothing is unpickled: :func:`load_checkpoint` uses ``torch.load(..., weights_only=True)`` and refuses a
foreign file, another architecture or mismatched weights with :class:`~companion.errors.ModelError`.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from companion.core.heatmaps import CHANNEL_NAMES
from companion.errors import ModelError
from companion.perception.model import SkeletonCNN, SkeletonCNNConfig

FORMAT = "turbine_loc.skeleton_cnn"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class Checkpoint:
    """A loaded checkpoint: the rebuilt model (eval mode), its config, metadata, training state if any."""

    path: Path
    model: SkeletonCNN
    config: SkeletonCNNConfig
    metadata: dict[str, Any]
    training_state: dict[str, Any] | None


def git_revision() -> str:
    """The current git commit (short) with a ``+dirty`` mark, or ``"unknown"``."""
    try:
        root = Path(__file__).resolve().parents[2]
        rev = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True, timeout=5, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", "companion/perception"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=5,
        ).stdout.strip()
        return rev + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def base_metadata(config: SkeletonCNNConfig) -> dict[str, Any]:
    return {
        "input_width_px": config.input_width_px,
        "input_height_px": config.input_height_px,
        "input_channels": list(config.input_channel_names),
        "output_channels": list(CHANNEL_NAMES),
        "git_revision": git_revision(),
        "torch_version": torch.__version__,
    }


def save_checkpoint(
    path: Path,
    model: torch.nn.Module,
    config: SkeletonCNNConfig,
    metadata: dict[str, Any],
    training_state: dict[str, Any] | None = None,
) -> None:
    """Write atomically (temp file + rename). ``metadata`` must be JSON-serialisable."""
    try:
        meta_json = json.dumps({**base_metadata(config), **metadata}, sort_keys=True)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"checkpoint metadata is not JSON-serialisable: {exc}") from exc
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    obj: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model_config": config.to_dict(),
        "state_dict": state,
        "metadata_json": meta_json,
    }
    if training_state is not None:
        obj["training_state"] = training_state
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + f".tmp{os.getpid()}")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _load_failure(exc: Exception) -> str:
    """What matters in torch's long, multi-line refusal, first: it is not plain tensors, and why."""
    text = str(exc)
    detail = re.search(r"WeightsUnpickler error:\s*(.*?)\s*(?:Check the documentation|$)", text, re.S)
    if detail or "weights_only" in text:
        why = " ".join(detail.group(1).split())[:160] if detail else "not plain tensors"
        return ("refused, not loaded: not a weights-only checkpoint (torch's weights-only loader: "
                f"{why or 'not plain tensors'}); loading it fully could execute code it holds, so use a checkpoint "
                "written by companion train")
    lines = [ln.strip() for ln in text.strip().splitlines() if ln.strip()]
    first = lines[0] if lines else type(exc).__name__
    return f"not a loadable torch checkpoint ({first[:200]})"


def load_checkpoint(path: Path | str, expect_use_prior: bool | None = None, map_location: str = "cpu") -> Checkpoint:
    """Load and validate a checkpoint; the model is returned in eval mode.

    Raises:
        ModelError: missing file, not a torch file, not our format, wrong architecture or weights.
    """
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: checkpoint file does not exist")
    try:
        with warnings.catch_warnings():  # torch warns on stderr about pickle protocols: the error says it all
            warnings.simplefilter("ignore")
            obj = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many types (UnpicklingError, RuntimeError, EOFError, ...)
        raise ModelError(f"{path}: {_load_failure(exc)}") from exc
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise ModelError(f"{path}: not a turbine-loc skeleton CNN checkpoint (format field missing or foreign)")
    if obj.get("format_version") != FORMAT_VERSION:
        raise ModelError(f"{path}: checkpoint format version {obj.get('format_version')!r}, expected {FORMAT_VERSION}")
    try:
        config = SkeletonCNNConfig.from_dict(obj.get("model_config"))  # type: ignore[arg-type]
    except ModelError as exc:
        raise ModelError(f"{path}: {exc}") from exc
    state = obj.get("state_dict")
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ModelError(f"{path}: state_dict missing or not a dict of tensors")
    model = SkeletonCNN(config)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        lines = str(exc).strip().splitlines()
        raise ModelError(f"{path}: weights do not match the architecture: {' '.join(lines[:2])[:300]}") from exc
    try:
        metadata = json.loads(obj.get("metadata_json", "{}"))
    except (TypeError, json.JSONDecodeError) as exc:
        raise ModelError(f"{path}: metadata_json is not valid JSON") from exc
    if expect_use_prior is not None and config.use_prior != expect_use_prior:
        want = "with priors (10 input channels)" if expect_use_prior else "without priors (3 input channels)"
        raise ModelError(f"{path}: expected a model {want}, got in_channels={config.in_channels}")
    model.eval()
    ts = obj.get("training_state")
    return Checkpoint(path, model, config, metadata, ts if isinstance(ts, dict) else None)
