"""Extra training augmentation (annotator.method.augment): exact pixels on tiny images, seeded, validated."""

from __future__ import annotations

import numpy as np
import pytest

from annotator.method.augment import Augmentation, AugmentError, augment_images, shift_hue_saturation


def ramp(m: int = 2, size: int = 4) -> np.ndarray:
    """Image i has pixel (y, x) = (10 x + i, 20 y, 30), all different across x."""
    out = np.zeros((m, size, size, 3), np.uint8)
    for i in range(m):
        out[i, :, :, 0] = 10 * np.arange(size)[None, :] + i
        out[i, :, :, 1] = 20 * np.arange(size)[:, None]
        out[i, :, :, 2] = 30
    return out


def test_default_does_nothing_and_consumes_no_randomness():
    images, rng = ramp(), np.random.default_rng(5)
    assert not Augmentation().active
    assert np.array_equal(augment_images(images, Augmentation(), rng), ramp())
    assert rng.random() == np.random.default_rng(5).random()


def test_flip_always_mirrors_every_image_exactly():
    images = augment_images(ramp(), Augmentation(flip=1.0), np.random.default_rng(0))
    assert np.array_equal(images, ramp()[:, :, ::-1])
    assert images[0, 0, 0, 0] == 30 and images[1, 0, 3, 0] == 1


def test_grayscale_makes_the_three_channels_equal_to_the_luma():
    images = augment_images(ramp(1), Augmentation(grayscale=1.0), np.random.default_rng(0))
    assert np.array_equal(images[..., 0], images[..., 1]) and np.array_equal(images[..., 1], images[..., 2])
    # OpenCV luma 0.299 R + 0.587 G + 0.114 B of (30, 20, 30) at (y=1, x=3): 8.97 + 11.74 + 3.42 = 24.13
    assert images[0, 1, 3, 0] == 24


def test_hue_rotation_of_pure_red_gives_green_and_saturation_zero_gives_gray():
    red = np.zeros((1, 1, 3), np.uint8)
    red[..., 0] = 255
    assert shift_hue_saturation(red, 60.0, 1.0).tolist() == [[[0, 255, 0]]]  # 60 steps = 120 degrees
    assert shift_hue_saturation(red, -60.0, 1.0).tolist() == [[[0, 0, 255]]]
    assert shift_hue_saturation(red, 0.0, 0.0).tolist() == [[[255, 255, 255]]]


def test_blur_keeps_a_flat_image_flat_and_smooths_an_edge():
    flat = np.full((1, 5, 5, 3), 77, np.uint8)
    assert np.array_equal(augment_images(flat, Augmentation(blur=1.0, blur_sigma=2.0), np.random.default_rng(0)),
                          np.full((1, 5, 5, 3), 77, np.uint8))
    edge = np.zeros((1, 5, 5, 3), np.uint8)
    edge[:, :, 3:] = 200
    out = augment_images(edge, Augmentation(blur=1.0, blur_sigma=2.0), np.random.default_rng(0))
    assert 0 < out[0, 2, 2, 0] < 200 and out[0, 2, 0, 0] < out[0, 2, 4, 0]


def test_same_seed_same_images():
    aug = Augmentation(hue=30, saturation=0.4, grayscale=0.3, blur=0.5, flip=0.5)
    big = np.random.default_rng(1).integers(0, 256, (6, 8, 8, 3), dtype=np.uint8)
    a = augment_images(big.copy(), aug, np.random.default_rng(3))
    b = augment_images(big.copy(), aug, np.random.default_rng(3))
    assert np.array_equal(a, b) and not np.array_equal(a, big)


@pytest.mark.parametrize(
    "kwargs, message",
    [({"hue": 200}, "hue must be"), ({"saturation": 1.0}, "saturation must be"),
     ({"flip": 1.5}, "flip is a probability"), ({"blur_sigma": 0}, "blur_sigma")],
)
def test_bad_parameters_are_named(kwargs, message):
    with pytest.raises(AugmentError, match=message):
        Augmentation(**kwargs)


def test_bad_images_are_rejected():
    with pytest.raises(ValueError, match=r"\(M, H, W, 3\) uint8"):
        augment_images(np.zeros((2, 4, 4), np.uint8), Augmentation(flip=1.0), np.random.default_rng(0))
