"""The one place that maps between an original image and a SAM model's square input frame.

Like segment-anything's ``ResizeLongestSide``: the image is resized so its longest side is ``target_length``
(aspect kept), then zero-padded at the bottom/right to ``target_length`` x ``target_length``. SAM 2 instead
stretches the image to the square (``preserve_aspect=False``, no padding). All coordinates are continuous
pixel coordinates (pixel i covers [i, i+1)), x right, y down; boxes are XYXY.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from realm.errors import ConfigError

IMAGENET_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
"""SAM's (and SAM 2's) default per-channel pixel mean, for images scaled to [0, 1]."""
IMAGENET_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)
"""SAM's (and SAM 2's) default per-channel pixel std, for images scaled to [0, 1]."""

ArrayT = TypeVar("ArrayT", np.ndarray, torch.Tensor)


@dataclass(frozen=True)
class ResizeLongestSide:
    """Original image (H, W) <-> model input (T, T) for one image size.

    The resized content occupies ``[0, resized_w) x [0, resized_h)`` of the input; the rest is padding.
    Coordinates scale per axis by ``resized / original`` (the rounding of the resized size makes the two
    factors differ slightly), which is exactly how the pixels are resampled, so maps are exact inverses.
    """

    orig_hw: tuple[int, int]
    """Original image (height, width) in pixels."""
    target_length: int = 1024
    """Side of the square model input (SAM: 1024)."""
    preserve_aspect: bool = True
    """True: resize the longest side to ``target_length`` and pad (SAM); False: stretch to the square (SAM 2)."""

    def __post_init__(self) -> None:
        h, w = (int(v) for v in self.orig_hw)
        if h <= 0 or w <= 0:
            raise ConfigError(f"image size {self.orig_hw}: height and width must be positive")
        if int(self.target_length) <= 0:
            raise ConfigError(f"target_length {self.target_length}: must be positive")
        object.__setattr__(self, "orig_hw", (h, w))

    # ------------------------------------------------------------------ sizes
    @property
    def resized_hw(self) -> tuple[int, int]:
        """(height, width) of the resized image content inside the input."""
        t = int(self.target_length)
        if not self.preserve_aspect:
            return t, t
        h, w = self.orig_hw
        scale = t / max(h, w)
        # Same rounding as segment-anything / transformers: int(x + 0.5); the longest side is exactly t.
        return min(t, max(1, int(h * scale + 0.5))), min(t, max(1, int(w * scale + 0.5)))

    @property
    def input_hw(self) -> tuple[int, int]:
        """(height, width) of the model input: always the padded square."""
        return int(self.target_length), int(self.target_length)

    @property
    def scale_xy(self) -> tuple[float, float]:
        """(sx, sy): input pixels per original pixel along x and y."""
        (h, w), (rh, rw) = self.orig_hw, self.resized_hw
        return rw / w, rh / h

    # ------------------------------------------------------------ coordinates
    def points_to_input(self, xy: ArrayT) -> ArrayT:
        """(..., 2) xy in original pixels -> model-input pixels."""
        sx, sy = self.scale_xy
        return _mul_last(xy, (sx, sy))

    def points_to_orig(self, xy: ArrayT) -> ArrayT:
        """(..., 2) xy in model-input pixels -> original pixels."""
        sx, sy = self.scale_xy
        return _mul_last(xy, (1.0 / sx, 1.0 / sy))

    def boxes_to_input(self, boxes: ArrayT) -> ArrayT:
        """(..., 4) XYXY in original pixels -> model-input pixels."""
        sx, sy = self.scale_xy
        return _mul_last(boxes, (sx, sy, sx, sy))

    def boxes_to_orig(self, boxes: ArrayT) -> ArrayT:
        """(..., 4) XYXY in model-input pixels -> original pixels."""
        sx, sy = self.scale_xy
        return _mul_last(boxes, (1.0 / sx, 1.0 / sy, 1.0 / sx, 1.0 / sy))

    # ----------------------------------------------------------------- pixels
    def resize_image(self, image: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 -> (resized_h, resized_w, 3) uint8, bilinear (PIL, antialiased when shrinking)."""
        self._check_image(image)
        rh, rw = self.resized_hw
        if (rh, rw) == self.orig_hw:
            return np.ascontiguousarray(image)
        return np.asarray(Image.fromarray(image).resize((rw, rh), Image.Resampling.BILINEAR))

    def pixel_values(
        self,
        image: np.ndarray,
        *,
        mean: Sequence[float] = IMAGENET_MEAN,
        std: Sequence[float] = IMAGENET_STD,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> torch.Tensor:
        """(H, W, 3) uint8 RGB -> (1, 3, T, T) model input: resized, scaled to [0, 1], normalised, zero-padded."""
        resized = self.resize_image(image)
        x = (
            torch.from_numpy(np.array(resized, copy=True))
            .to(device=device, dtype=torch.float32)
            .permute(2, 0, 1)
            / 255.0
        )
        m = torch.tensor(list(mean), device=device, dtype=torch.float32).view(3, 1, 1)
        s = torch.tensor(list(std), device=device, dtype=torch.float32).view(3, 1, 1)
        x = (x - m) / s
        t = int(self.target_length)
        rh, rw = self.resized_hw
        x = F.pad(x, (0, t - rw, 0, t - rh), value=0.0)  # pad AFTER normalising: padding is exactly 0
        assert x.shape == (3, t, t), x.shape
        return x.unsqueeze(0).to(dtype)

    def logits_to_orig(self, logits: torch.Tensor) -> torch.Tensor:
        """(..., h, w) low-res mask logits over the input square -> (..., H, W) float32 over the original.

        Bilinear upsampling to the input square, padding cropped away, bilinear resize to the original size.
        """
        assert logits.ndim >= 2, logits.shape
        lead = logits.shape[:-2]
        x = logits.reshape(-1, 1, *logits.shape[-2:]).float()
        t = int(self.target_length)
        rh, rw = self.resized_hw
        if x.shape[0] == 0:
            return x.new_zeros((*lead, *self.orig_hw))
        x = F.interpolate(x, size=(t, t), mode="bilinear", align_corners=False)
        x = x[..., :rh, :rw]
        if (rh, rw) != self.orig_hw:
            x = F.interpolate(x, size=self.orig_hw, mode="bilinear", align_corners=False)
        return x.reshape(*lead, *self.orig_hw)

    def _check_image(self, image: np.ndarray) -> None:
        check_rgb_image(image)
        if tuple(image.shape[:2]) != self.orig_hw:
            raise ConfigError(f"image of size {image.shape[:2]}: this transform is for {self.orig_hw}")


def check_rgb_image(image: np.ndarray) -> tuple[int, int]:
    """Raise ConfigError unless ``image`` is (H, W, 3) uint8 with H, W > 0; return (H, W)."""
    if not (isinstance(image, np.ndarray) and image.ndim == 3 and image.shape[2] == 3):
        raise ConfigError(f"image of shape {getattr(image, 'shape', None)}: expected (H, W, 3) uint8 RGB")
    if image.dtype != np.uint8:
        raise ConfigError(f"image dtype {image.dtype}: expected uint8 RGB")
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise ConfigError(f"image of shape {image.shape}: empty")
    return int(image.shape[0]), int(image.shape[1])


def _mul_last(coords: ArrayT, factors: tuple[float, ...]) -> ArrayT:
    """Multiply the last axis of ``coords`` elementwise by ``factors`` (numpy or torch, float result)."""
    if coords.shape[-1] != len(factors):
        raise ConfigError(f"coordinates of shape {tuple(coords.shape)}: last axis must be {len(factors)}")
    if isinstance(coords, torch.Tensor):
        dt = coords.dtype if coords.is_floating_point() else torch.float32
        return coords.to(dt) * torch.tensor(factors, dtype=dt, device=coords.device)
    return np.asarray(coords, dtype=np.float64) * np.asarray(factors, dtype=np.float64)
