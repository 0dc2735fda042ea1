"""The transfer preset's feature arithmetic, exact on tiny arrays (annotator.method.features)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from annotator.method.features import (
    TURN_RATE_SCALE,
    FeatureError,
    FeatureSpace,
    centred_mean,
    feature_stride,
    interpolate_rows,
    motion_features,
    sample_frames,
    standardise,
)


def test_the_backbone_looks_at_about_ten_frames_a_second() -> None:
    assert [feature_stride(f) for f in (2.0, 10.0, 20.0, 24.0, 30.0, 60.0)] == [1, 1, 2, 2, 3, 6]
    with pytest.raises(FeatureError, match="fps: expected a positive frame rate, got 0"):
        feature_stride(0)


def test_sampled_frames_always_include_the_last() -> None:
    assert sample_frames(10, 3).tolist() == [0, 3, 6, 9]
    assert sample_frames(11, 3).tolist() == [0, 3, 6, 9, 10]
    assert sample_frames(1, 3).tolist() == [0]
    with pytest.raises(FeatureError, match="at least one frame"):
        sample_frames(0, 3)


def test_rows_are_interpolated_linearly_between_sampled_frames() -> None:
    out = interpolate_rows(np.array([0, 2, 3]), np.array([[0.0, 10.0], [2.0, 10.0], [5.0, 4.0]]), 4)
    assert out.tolist() == [[0.0, 10.0], [1.0, 10.0], [2.0, 10.0], [5.0, 4.0]]
    same = np.arange(6, dtype=np.float32).reshape(3, 2)
    assert np.array_equal(interpolate_rows(np.arange(3), same, 3), same)
    with pytest.raises(FeatureError, match="2 frames for 3 rows"):
        interpolate_rows(np.array([0, 3]), same, 4)


def test_centred_mean_repeats_the_edges() -> None:
    out = centred_mean(np.array([[1.0], [2.0], [3.0], [4.0], [5.0]]), 3)
    assert np.allclose(out[:, 0], [4 / 3, 2, 3, 4, 14 / 3])
    assert np.allclose(centred_mean(np.array([[1.0], [3.0]]), 1), [[1.0], [3.0]])


def test_motion_is_heading_rate_in_degrees_per_second_and_speed() -> None:
    n, fps = 30, 10.0
    heading = 0.1 * np.arange(n)  # 0.1 rad a frame, to the left
    xy = np.stack([0.5 * np.arange(n), np.zeros(n)], 1)  # 0.5 units a frame
    m = motion_features(heading, xy, fps)
    assert m.shape == (n, 2) and m.dtype == np.float32
    assert np.allclose(m[:, 0], math.degrees(0.1) * fps, rtol=1e-5)
    assert np.allclose(m[:, 1], 5.0)
    with pytest.raises(FeatureError, match=r"expected N >= 2 headings and \(N, 2\) positions"):
        motion_features(heading, xy[:5], fps)


def test_standardise_makes_columns_zero_mean_unit_deviation_and_constant_columns_zero() -> None:
    x = np.array([[1.0, 5.0], [3.0, 5.0]])
    assert standardise(x).tolist() == [[-1.0, 0.0], [1.0, 0.0]]


def _appearance(n: int = 40, d: int = 6, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(n, d)) * np.array([5.0, 3.0, 2.0, 1.0, 0.5, 0.1])


def test_the_space_whitens_the_training_video_and_weighs_motion() -> None:
    a = _appearance()
    motion = np.zeros((40, 2))
    motion[:, 0] = np.where(np.arange(40) < 20, 16.0, -8.0)  # deg/s: |rate| / 8 is 2 then 1
    motion[:, 1] = 4.0
    space = FeatureSpace.fit(a, 3, motion_weight=2.5)
    v = space.vectors(a, motion)
    assert v.shape == (40, 5) and space.dim == 5
    assert np.allclose(np.cov(v[:, :3].T, bias=True), np.eye(3), atol=1e-5)
    assert np.allclose(v[:20, 3], 2.5 * 16 / TURN_RATE_SCALE) and np.allclose(v[20:, 3], 2.5 * 8 / TURN_RATE_SCALE)
    assert np.allclose(v[:, 4], 2.5)  # speed / its median


def test_each_video_is_standardised_by_its_own_statistics() -> None:
    a, motion = _appearance(), np.zeros((40, 2))
    space = FeatureSpace.fit(a, 4, 1.0)
    other = 3.0 * a + np.linspace(-7, 7, 6)  # another camera: every feature scaled and shifted
    assert np.allclose(space.vectors(other, motion), space.vectors(a, motion), atol=1e-5)


def test_the_space_refuses_what_it_cannot_fit() -> None:
    with pytest.raises(FeatureError, match="components: expected 1 to 6 for 40 frames of 6 features, got 7"):
        FeatureSpace.fit(_appearance(), 7, 1.0)
    with pytest.raises(FeatureError, match="motion_weight: expected a number >= 0"):
        FeatureSpace.fit(_appearance(), 2, -1.0)
    with pytest.raises(FeatureError, match="appearance: expected a finite"):
        FeatureSpace.fit(np.full((5, 3), np.nan), 2, 1.0)
    space = FeatureSpace.fit(_appearance(), 2, 1.0)
    with pytest.raises(FeatureError, match=r"expected \(N, 6\) appearance and \(N, 2\) motion"):
        space.vectors(_appearance()[:, :5], np.zeros((40, 2)))


def test_large_matrices_get_the_same_principal_axes_from_the_randomized_svd() -> None:
    from annotator.method.features import principal_axes

    rng = np.random.default_rng(1)
    latent = rng.normal(size=(600, 20)) * np.linspace(10, 1, 20)  # correlated columns, as real features are
    x = standardise(latent @ rng.normal(size=(20, 500)) + 0.1 * rng.normal(size=(600, 500)))
    assert min(x.shape) > 4 * 8 + 256  # the randomized branch
    singular, axes = principal_axes(x, 8)
    _, exact, vt = np.linalg.svd(x, full_matrices=False)
    assert np.allclose(singular, exact[:8], rtol=1e-6)
    assert np.allclose(np.abs(np.sum(axes * vt[:8].T, axis=0)), 1.0, atol=1e-6)  # the same axes, up to sign
    again, _ = principal_axes(x, 8)
    assert np.array_equal(again, singular)  # seeded: the same video always gets the same space
