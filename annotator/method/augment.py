"""Photometric and geometric augmentation of uint8 training images (beyond the crop and jitter).

Why these: on the synthetic drives the encoder first learned *where* a frame was (zone building
colours, roadside objects) rather than its scene category, because that is enough to tell a window
from its neighbours' windows. Each transform below removes a location cue the category does not
need:

- hue shift and saturation scaling: zone colours stop identifying a place;
- random grayscale: colour as a whole stops being a shortcut;
- Gaussian blur: fine texture (facade patterns, tree leaves) stops being a fingerprint;
- horizontal flip: a left turn becomes a right turn, both are TR; a pedestrian on the left is as
  alerting as one on the right; so the category survives while the side of the road a landmark
  stood on does not.

All transforms act on (M, S, S, 3) uint8 RGB arrays in place, per image, drawn from one numpy
Generator, so a seeded run stays reproducible (and a checkpoint's RNG state covers them).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..core.errors import ScenemarkError


class AugmentError(ScenemarkError, ValueError):
    """Augmentation parameters outside their valid range."""


@dataclass(frozen=True)
class Augmentation:
    """Which extra augmentations run, and how strongly; the default does nothing.

    ``hue`` is the largest hue shift in degrees (0-180), ``saturation`` the half-range of the
    saturation factor (factor in [1 - s, 1 + s]), ``grayscale`` / ``blur`` / ``flip`` the
    probability that an image is turned gray / blurred / mirrored, ``blur_sigma`` the largest blur
    sigma in pixels (drawn uniformly from [0.1, blur_sigma]).
    """

    hue: float = 0.0
    saturation: float = 0.0
    grayscale: float = 0.0
    blur: float = 0.0
    blur_sigma: float = 1.5
    flip: float = 0.0

    def __post_init__(self) -> None:
        if not 0 <= self.hue <= 180:
            raise AugmentError(f"hue must be a shift in degrees in [0, 180], got {self.hue!r}")
        if not 0 <= self.saturation < 1:
            raise AugmentError(f"saturation must be in [0, 1), got {self.saturation!r}")
        for name in ("grayscale", "blur", "flip"):
            value = getattr(self, name)
            if not 0 <= value <= 1:
                raise AugmentError(f"{name} is a probability and must be in [0, 1], got {value!r}")
        if not self.blur_sigma >= 0.1:
            raise AugmentError(f"blur_sigma must be >= 0.1 pixels, got {self.blur_sigma!r}")

    @property
    def active(self) -> bool:
        """Whether any transform can change an image."""
        return bool(self.hue or self.saturation or self.grayscale or self.blur or self.flip)


def augment_images(images: np.ndarray, aug: Augmentation, rng: np.random.Generator) -> np.ndarray:
    """Apply ``aug`` to every image of uint8 (M, S, S, 3) RGB ``images`` in place; returns them.

    Random draws happen for every image whether or not a transform fires, in a fixed order (flip,
    hue, saturation, grayscale, blur), so the stream consumed depends only on M.
    """
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise AugmentError(f"images must be (M, H, W, 3) uint8 RGB, got {images.shape} {images.dtype}")
    if not aug.active:
        return images
    m = images.shape[0]
    flip = rng.random(m) < aug.flip
    hue_shift = rng.uniform(-aug.hue, aug.hue, m) / 2.0  # OpenCV's uint8 hue runs 0..179 (2 degrees a step)
    sat_factor = rng.uniform(1 - aug.saturation, 1 + aug.saturation, m)
    gray = rng.random(m) < aug.grayscale
    blur = rng.random(m) < aug.blur
    sigma = rng.uniform(0.1, aug.blur_sigma, m)
    colour = aug.hue > 0 or aug.saturation > 0
    for i in range(m):
        img = images[i]
        if flip[i]:
            img[:] = img[:, ::-1].copy()
        if colour:
            img[:] = shift_hue_saturation(img, float(hue_shift[i]), float(sat_factor[i]))
        if gray[i]:
            img[:] = cv2.cvtColor(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)
        if blur[i]:
            cv2.GaussianBlur(img, (0, 0), float(sigma[i]), dst=img)
    return images


def shift_hue_saturation(image: np.ndarray, hue_steps: float, saturation_factor: float) -> np.ndarray:
    """One uint8 (H, W, 3) RGB image with hue rotated by ``hue_steps`` OpenCV steps (2 degrees each,
    wrapping at 180) and saturation multiplied by ``saturation_factor`` (clipped to 0..255)."""
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV).astype(np.float32)
    hsv[..., 0] = np.mod(hsv[..., 0] + hue_steps, 180.0)
    hsv[..., 1] = np.clip(hsv[..., 1] * saturation_factor, 0, 255)
    return cv2.cvtColor(_to_uint8_hsv(hsv), cv2.COLOR_HSV2RGB)


def _to_uint8_hsv(hsv: np.ndarray) -> np.ndarray:
    out = np.round(hsv)
    out[..., 0] = np.mod(out[..., 0], 180.0)  # 179.6 rounds to 180, which is hue 0 again
    return out.astype(np.uint8)
