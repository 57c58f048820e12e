"""The skeleton CNN (paper, section III-B): a small conv-deconv (U-Net-like) network.

Input: float32 tensor (B, C_in, H, W); ``C_in`` = 10 with priors (RGB in 0..1, then the 7 prior heatmaps in
the channel order of :data:`companion.core.heatmaps.CHANNEL_NAMES`) or 3 without (the ablation).
Output: float32 tensor (B, 7, H, W) in 0..1 (sigmoid): 3 line heatmaps then 4 point heatmaps.

Architecture: an encoder of ``len(widths)`` levels (3x3 conv + BN + ReLU blocks, 2x2 max-pooling between
levels) down to a bottleneck at 1/2**(levels-1) resolution, then a decoder of bilinear upsampling,
concatenation with the encoder feature of the same level (skip connection) and 3x3 conv blocks back to
full resolution, and a 1x1 convolution to the 7 heatmaps. H and W must be multiples of 2**(levels-1).

Where the prior enters (``prior_level``): 0 concatenates it with the RGB input, as the paper does. ``k`` > 0
feeds the encoder RGB only down to level ``k`` and concatenates the prior there, average-pooled to that
level's resolution (1/2**k). The full-resolution features and skip connections above level ``k`` then
carry image evidence only, so the precise position of every ridge and peak must come from the image, and
the prior (sigma 20 px, i.e. 20/2**k px at level ``k``) says which structure is the one to mark.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from torch import nn

from companion.core.heatmaps import CHANNEL_NAMES, N_CHANNELS
from companion.errors import ModelError, ValidationError

#: Names of the input channels of the with-prior network (RGB then the prior heatmaps).
INPUT_CHANNEL_NAMES_PRIOR: tuple[str, ...] = ("r", "g", "b") + tuple(f"prior_{n}" for n in CHANNEL_NAMES)
INPUT_CHANNEL_NAMES_NO_PRIOR: tuple[str, ...] = ("r", "g", "b")
ARCHITECTURE = "skeleton_unet"
ARCHITECTURE_VERSION = 1


@dataclass(frozen=True)
class SkeletonCNNConfig:
    """Architecture of :class:`SkeletonCNN` (everything needed to rebuild it from a checkpoint).

    Attributes:
        use_prior: True -> 10 input channels (RGB + 7 priors); False -> 3 (RGB only, the ablation).
        widths: channels of each encoder level, full resolution first (the last one is the bottleneck).
        depths: 3x3 conv blocks at each encoder level and at the decoder level of the same resolution.
        input_width_px, input_height_px: the frame size the network is trained and run at (320x240).
        prior_level: the encoder level the prior joins (0: the input, the paper's network; see the module
            docstring). Ignored without priors.
    """

    use_prior: bool = True
    widths: tuple[int, ...] = (8, 16, 32, 64, 96)
    depths: tuple[int, ...] = (1, 1, 2, 2, 2)
    input_width_px: int = 320
    input_height_px: int = 240
    prior_level: int = 0
    out_channels: int = N_CHANNELS
    architecture: str = ARCHITECTURE
    version: int = ARCHITECTURE_VERSION
    extra: dict[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        if len(self.widths) < 2 or any(int(w) <= 0 for w in self.widths):
            raise ValidationError(f"widths must be >= 2 positive ints, got {self.widths}")
        if len(self.depths) != len(self.widths) or any(int(d) < 1 for d in self.depths):
            raise ValidationError(f"depths must be one int >= 1 per level, got {self.depths} for widths {self.widths}")
        if not 0 <= int(self.prior_level) < len(self.widths):
            raise ValidationError(f"prior_level must be within [0, {len(self.widths) - 1}], got {self.prior_level}")
        m = self.size_multiple
        if self.input_width_px % m or self.input_height_px % m:
            raise ValidationError(
                f"input size {self.input_width_px}x{self.input_height_px} must be a multiple of {m} "
                f"for {len(self.widths)} levels"
            )
        object.__setattr__(self, "widths", tuple(int(w) for w in self.widths))
        object.__setattr__(self, "depths", tuple(int(d) for d in self.depths))

    @property
    def in_channels(self) -> int:
        return 3 + N_CHANNELS if self.use_prior else 3

    @property
    def size_multiple(self) -> int:
        return 2 ** (len(self.widths) - 1)

    @property
    def input_channel_names(self) -> tuple[str, ...]:
        return INPUT_CHANNEL_NAMES_PRIOR if self.use_prior else INPUT_CHANNEL_NAMES_NO_PRIOR

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["widths"] = list(self.widths)
        d["depths"] = list(self.depths)
        d.pop("extra")
        return d

    @staticmethod
    def from_dict(d: dict[str, Any]) -> SkeletonCNNConfig:
        """Rebuild from :meth:`to_dict` output; a foreign architecture gets :class:`ModelError`."""
        if not isinstance(d, dict):
            raise ModelError(f"model config must be a dict, got {type(d).__name__}")
        if d.get("architecture") != ARCHITECTURE:
            raise ModelError(f"checkpoint architecture is {d.get('architecture')!r}, expected {ARCHITECTURE!r}")
        if d.get("version") != ARCHITECTURE_VERSION:
            raise ModelError(f"checkpoint architecture version {d.get('version')!r}, expected {ARCHITECTURE_VERSION}")
        known = {"use_prior", "widths", "depths", "input_width_px", "input_height_px", "prior_level", "out_channels"}
        unknown = set(d) - known - {"architecture", "version"}
        if unknown:
            raise ModelError(f"model config has unknown fields {sorted(unknown)}")
        try:
            return SkeletonCNNConfig(
                use_prior=bool(d["use_prior"]),
                widths=tuple(int(w) for w in d["widths"]),
                depths=tuple(int(k) for k in d["depths"]),
                input_width_px=int(d["input_width_px"]),
                input_height_px=int(d["input_height_px"]),
                prior_level=int(d.get("prior_level", 0)),  # absent in checkpoints from before the option
                out_channels=int(d["out_channels"]),
            )
        except (KeyError, TypeError, ValueError, ValidationError) as exc:
            raise ModelError(f"model config is malformed: {exc}") from exc


def _block(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


def _stage(c_in: int, c_out: int, n: int) -> nn.Sequential:
    return nn.Sequential(*[_block(c_in if k == 0 else c_out, c_out) for k in range(n)])


class SkeletonCNN(nn.Module):
    """Conv-deconv heatmap network. ``forward(x (B, C_in, H, W) float32) -> (B, 7, H, W) in 0..1``."""

    def __init__(self, config: SkeletonCNNConfig | None = None) -> None:
        super().__init__()
        self.config = config or SkeletonCNNConfig()
        w = self.config.widths
        n = self.config.depths
        self.enc = nn.ModuleList()
        #: encoder level the prior channels join (None: no prior)
        self.prior_level: int | None = self.config.prior_level if self.config.use_prior else None
        c_prev = 3 if self.prior_level else self.config.in_channels
        for i, c in enumerate(w):
            extra = N_CHANNELS if self.prior_level and i == self.prior_level else 0
            self.enc.append(_stage(c_prev + extra, c, n[i]))
            c_prev = c
        self.pool = nn.MaxPool2d(2)
        self.dec = nn.ModuleList()
        for i in range(len(w) - 2, -1, -1):
            self.dec.append(_stage(c_prev + w[i], w[i], n[i]))
            c_prev = w[i]
        self.head = nn.Conv2d(c_prev, self.config.out_channels, 1)
        # Heatmaps are ~97 % background: start the sigmoid near 0 (0.018) instead of 0.5.
        nn.init.constant_(self.head.bias, -4.0)

    def check_input(self, x: torch.Tensor) -> None:
        """Raise :class:`ValidationError` unless ``x`` is float32 (B, C_in, H, W) with H, W multiples."""
        if not isinstance(x, torch.Tensor):
            raise ValidationError(f"CNN input must be a torch.Tensor, got {type(x).__name__}")
        if x.dtype != torch.float32:
            raise ValidationError(f"CNN input must be float32, got {x.dtype}")
        c = self.config.in_channels
        if x.ndim != 4 or x.shape[1] != c:
            raise ValidationError(
                f"CNN input must have shape (B, {c}, H, W) "
                f"({'RGB + 7 priors' if self.config.use_prior else 'RGB only'}), got {tuple(x.shape)}"
            )
        m = self.config.size_multiple
        if x.shape[2] % m or x.shape[3] % m:
            raise ValidationError(f"CNN input H and W must be multiples of {m}, got {tuple(x.shape[2:])}")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not torch.jit.is_tracing() and not torch.compiler.is_compiling():
            self.check_input(x)
        skips: list[torch.Tensor] = []
        prior: torch.Tensor | None = None
        if self.prior_level:
            x, prior = x[:, :3], x[:, 3:]
        for i, stage in enumerate(self.enc):
            if i > 0:
                x = self.pool(x)
            if prior is not None and i == self.prior_level:
                k = 2**i
                x = torch.cat([x, nn.functional.avg_pool2d(prior, kernel_size=k, stride=k)], dim=1)
            x = stage(x)
            skips.append(x)
        skips.pop()
        for stage in self.dec:
            s = skips.pop()
            x = nn.functional.interpolate(x, size=s.shape[2:], mode="bilinear", align_corners=False)
            x = stage(torch.cat([x, s], dim=1))
        return torch.sigmoid(self.head(x))


def build_model(config: SkeletonCNNConfig | None = None) -> SkeletonCNN:
    return SkeletonCNN(config)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def count_macs(model: SkeletonCNN, width_px: int | None = None, height_px: int | None = None) -> int:
    """Multiply-accumulates of one forward pass at the given size (convolutions only; FLOPs ~ 2 x MACs)."""
    W = width_px or model.config.input_width_px
    H = height_px or model.config.input_height_px
    total = 0

    def hook(mod: nn.Module, inp: tuple[torch.Tensor, ...], out: torch.Tensor) -> None:
        nonlocal total
        assert isinstance(mod, nn.Conv2d)
        k = mod.kernel_size[0] * mod.kernel_size[1]
        total += int(out.numel() // out.shape[0]) * (mod.in_channels // mod.groups) * k

    handles = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, nn.Conv2d)]
    try:
        was = model.training
        model.eval()
        with torch.inference_mode():
            model(torch.zeros(1, model.config.in_channels, H, W))
        model.train(was)
    finally:
        for h in handles:
            h.remove()
    return total
