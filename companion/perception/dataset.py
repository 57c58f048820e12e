"""Training / evaluation samples for the skeleton CNN: image + prior heatmaps -> label heatmaps.

Each sample (paper, section III-B):

1. the image is read and resized to the model input size (W, H); its landmarks / lines follow;
2. training only: one random augmentation (translation, rotation, scale, horizontal flip, colour, noise,
   blur) is applied to the image and, through the same affine map, to the landmarks and lines;
3. labels: :func:`render_heatmaps` of the (augmented) skeleton with sigma 5 px;
4. prior: :func:`affine_perturb` of the skeleton (a GPS/IMU-like error) rendered with sigma 20 px;
5. training only: a random crop of ``crop`` (w, h) from image, prior and label alike.

Randomness comes from ``numpy.random.default_rng([seed, epoch, index])``, so a sample is the same in
every process, worker and after resuming.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from numpy.typing import NDArray
from torch.utils.data import Dataset

from companion.core.heatmaps import (
    LABEL_SIGMA_PX,
    PRIOR_AFFINE_RANGES,
    PRIOR_SIGMA_PX,
    ProjectedSkeleton,
    affine_perturb,
    apply_affine,
    jitter_landmarks,
    render_heatmaps,
)
from companion.errors import DataError
from companion.perception.coco import LabelledImage


@dataclass(frozen=True)
class AugmentConfig:
    """Per-sample random augmentation ranges (applied to image and landmarks together)."""

    max_translation_frac: float = 0.15
    max_rotation_deg: float = 12.0
    max_log_scale: float = 0.35
    flip_prob: float = 0.5
    brightness: float = 0.25
    contrast: float = 0.35
    saturation: float = 0.4
    channel_gain: float = 0.08
    noise_std: float = 0.03
    blur_prob: float = 0.2
    #: Training priors: :func:`~companion.core.heatmaps.affine_perturb`'s ranges times this (1: the paper's
    #: recipe as used for validation and evaluation) ...
    prior_error_scale: float = 1.0
    #: ... plus an independent shift of each landmark and line (px at the network input, 1 sigma; 0: none).
    prior_jitter_px: float = 0.0

    def scaled(self, k: float) -> AugmentConfig:
        """Stronger (k > 1) or weaker geometric / colour ranges (used for the few real photos)."""
        return AugmentConfig(
            self.max_translation_frac * k,
            self.max_rotation_deg * k,
            self.max_log_scale * k,
            self.flip_prob,
            self.brightness * k,
            self.contrast * k,
            self.saturation * k,
            self.channel_gain * k,
            self.noise_std,
            self.blur_prob,
            self.prior_error_scale,
            self.prior_jitter_px,
        )


@dataclass(frozen=True)
class SampleSpec:
    """One entry of a sample list: the image and how hard to augment it (1 = default)."""

    item: LabelledImage
    augment_strength: float = 1.0


def read_rgb(path: Path) -> NDArray[np.uint8]:
    """Read an image file as RGB uint8 (H, W, 3); unreadable files get :class:`DataError`."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DataError(f"{path}: cannot read image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def resize_rgb(rgb: NDArray[np.uint8], width_px: int, height_px: int) -> NDArray[np.uint8]:
    """Resize to the model input size (area interpolation when shrinking)."""
    h, w = rgb.shape[:2]
    if (w, h) == (width_px, height_px):
        return rgb
    interp = cv2.INTER_AREA if w > width_px else cv2.INTER_LINEAR
    return cv2.resize(rgb, (width_px, height_px), interpolation=interp)


def _colour(img: NDArray[np.float32], cfg: AugmentConfig, rng: np.random.Generator) -> NDArray[np.float32]:
    f32 = np.float32
    img = img * f32(1.0 + rng.uniform(-cfg.brightness, cfg.brightness))
    mean = f32(img.mean())
    img = (img - mean) * f32(1.0 + rng.uniform(-cfg.contrast, cfg.contrast)) + mean
    grey = img.mean(axis=2, keepdims=True)
    img = (img - grey) * f32(1.0 + rng.uniform(-cfg.saturation, cfg.saturation)) + grey
    img = img * (1.0 + rng.uniform(-cfg.channel_gain, cfg.channel_gain, size=3)).astype(np.float32)
    if rng.random() < cfg.blur_prob:
        img = cv2.GaussianBlur(img, (0, 0), sigmaX=float(rng.uniform(0.5, 1.5)))
    if cfg.noise_std > 0:
        img = img + np.float32(rng.uniform(0, cfg.noise_std)) * rng.standard_normal(img.shape, dtype=np.float32)
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def _geometric(
    rgb: NDArray[np.uint8], proj: ProjectedSkeleton, cfg: AugmentConfig, rng: np.random.Generator
) -> tuple[NDArray[np.uint8], ProjectedSkeleton]:
    H, W = rgb.shape[:2]
    ang = np.radians(rng.uniform(-cfg.max_rotation_deg, cfg.max_rotation_deg))
    s = float(np.exp(rng.uniform(-cfg.max_log_scale, cfg.max_log_scale)))
    A = s * np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    if rng.random() < cfg.flip_prob:
        A = A @ np.array([[-1.0, 0.0], [0.0, 1.0]])
    t = rng.uniform(-cfg.max_translation_frac, cfg.max_translation_frac, size=2) * np.array([W, H])
    c = np.array([(W - 1) / 2.0, (H - 1) / 2.0])
    b = c + t - A @ c
    M = np.hstack([A, b[:, None]]).astype(np.float64)
    out = cv2.warpAffine(rgb, M, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out, apply_affine(proj, A, b)


class SkeletonDataset(Dataset[tuple[torch.Tensor, torch.Tensor]]):
    """Samples ``(x (C_in, h, w) float32, y (7, h, w) float32)``; C_in = 10 with priors, 3 without.

    Args:
        specs: the images (with their augmentation strength).
        width_px, height_px: model input size every image is resized to.
        use_prior: include the 7 prior channels in ``x``.
        train: augment and crop (else the image is used as is, with a seeded prior error).
        crop: (w, h) random crop in training (None = full frames).
        seed: base seed of the per-sample random generators.
    """

    def __init__(
        self,
        specs: list[SampleSpec],
        width_px: int,
        height_px: int,
        use_prior: bool = True,
        train: bool = True,
        crop: tuple[int, int] | None = None,
        seed: int = 0,
        augment: AugmentConfig | None = None,
        cache_images: bool = True,
    ) -> None:
        self.specs = list(specs)
        self.W, self.H = int(width_px), int(height_px)
        self.use_prior = use_prior
        self.train = train
        self.crop = crop
        self.seed = int(seed)
        self.augment = augment or AugmentConfig()
        self.epoch = 0
        self._cache: dict[str, NDArray[np.uint8]] | None = {} if cache_images else None
        #: decoded synthetic frames kept (real photos, few but large to decode, are always kept)
        self.cache_limit = 2000

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.specs)

    def _image(self, index: int) -> NDArray[np.uint8]:
        path = self.specs[index].item.file_path
        key = str(path)
        if self._cache is not None and key in self._cache:
            return self._cache[key]
        img = resize_rgb(read_rgb(path), self.W, self.H)
        if self._cache is not None and (
            self.specs[index].augment_strength != 1.0 or len(self._cache) < self.cache_limit
        ):
            self._cache[key] = img
        return img

    def sample_arrays(
        self, index: int, crop: bool = False
    ) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32], ProjectedSkeleton]:
        """``(rgb (h, w, 3) float32 0..1, prior (7, h, w), label (7, h, w), projected skeleton)``.

        ``crop`` True (training with a crop size): the arrays are the random crop (the projection stays
        in full-frame coordinates); colour augmentation is applied after cropping (cheaper).
        """
        spec = self.specs[index]
        rng = np.random.default_rng([self.seed, self.epoch if self.train else 0, index])
        rgb = self._image(index)
        it = spec.item
        proj = it.projected()
        if (it.width_px, it.height_px) != (self.W, self.H):
            proj = proj.scaled(self.W, self.H)
        cfg = self.augment.scaled(spec.augment_strength) if spec.augment_strength != 1.0 else self.augment
        if self.train:
            rgb, proj = _geometric(rgb, proj, cfg, rng)
        label = render_heatmaps(proj, LABEL_SIGMA_PX)
        prior = render_heatmaps(self._prior_error(proj, cfg, rng), PRIOR_SIGMA_PX)
        if crop and self.crop is not None:
            cw, ch = self.crop
            x0 = int(rng.integers(0, self.W - cw + 1))
            y0 = int(rng.integers(0, self.H - ch + 1))
            rgb = rgb[y0 : y0 + ch, x0 : x0 + cw]
            label = label[:, y0 : y0 + ch, x0 : x0 + cw]
            prior = prior[:, y0 : y0 + ch, x0 : x0 + cw]
        img = rgb.astype(np.float32) * np.float32(1.0 / 255.0)
        if self.train:
            img = _colour(img, cfg, rng)
        return img, prior, label, proj

    def _prior_error(self, proj: ProjectedSkeleton, cfg: AugmentConfig, rng: np.random.Generator) -> ProjectedSkeleton:
        """The landmarks the prior is rendered from: the paper's affine error (validation: always exactly that)."""
        if not self.train:
            return affine_perturb(proj, rng)
        out = affine_perturb(proj, rng, *(cfg.prior_error_scale * r for r in PRIOR_AFFINE_RANGES))
        return jitter_landmarks(out, rng, cfg.prior_jitter_px)  # no draw at all when the jitter is 0

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        img, prior, label, _ = self.sample_arrays(index, crop=self.train)
        chw = img.transpose(2, 0, 1)
        x = np.concatenate([chw, prior], axis=0) if self.use_prior else np.ascontiguousarray(chw)
        return torch.from_numpy(x), torch.from_numpy(np.ascontiguousarray(label))
