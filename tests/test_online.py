"""Online labelling: frame by frame, the same labels as the offline pipeline, latency measured."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from annotator.media.framecache import build_cache
from annotator.media.video import open_source
from annotator.media.videowrite import write_h264
from annotator.method.ds import ds_histograms
from annotator.method.embed import embed_frames
from annotator.method.labelling import label_frames
from annotator.method.model import EncoderConfig, build_encoder
from annotator.method.online import (
    OnlineError,
    OnlineLabel,
    OnlineLabeler,
    file_model_frames,
    label_stream,
    model_frames_of,
    summarize,
)

BINS = 200  # a random encoder puts every similarity in [0.87, 1]: fine bins tell frames apart


def moving_bars(n: int, w: int = 160, h: int = 96) -> list[np.ndarray]:
    """Frames with a bright bar sweeping right and a colour that changes halfway."""
    frames = []
    for k in range(n):
        f = np.full((h, w, 3), 40 if k < n // 2 else 160, np.uint8)
        x = (k * 7) % (w - 12)
        f[:, x : x + 12] = (250, 200, 30)
        frames.append(f)
    return frames


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("online") / "clip.mp4"
    write_h264(path, moving_bars(24), fps=12.0, gop=50)
    return path


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return build_encoder(EncoderConfig(input_size=64, embed_dim=16, width=0.25, head_hidden=0)).eval()


@pytest.mark.parametrize("size", [(160, 96), (640, 360)])  # model frames from the source / from the display frame
def test_file_frames_are_the_cache_model_frames(tmp_path: Path, size) -> None:
    clip = tmp_path / "c.mp4"
    write_h264(clip, moving_bars(6, *size), fps=12.0)
    cache = build_cache(open_source(clip), tmp_path / "cache")
    online = np.stack(list(file_model_frames(str(clip))))
    assert online.shape == cache.model_frames.shape
    assert np.array_equal(online, np.asarray(cache.model_frames))


def test_online_labels_equal_offline_labels(clip: Path, model) -> None:
    frames = np.stack(list(file_model_frames(str(clip))))
    z = embed_frames(model, frames, precision="fp32")
    profiles = np.stack([ds_histograms(z[i : i + 1], z, bins=BINS)[0] for i in (0, 12, 23)])
    offline_labels, offline_div = label_frames(ds_histograms(z, z, bins=BINS), profiles)

    labeler = OnlineLabeler(model, z, profiles, BINS, precision="fp32")
    results = list(label_stream(labeler, file_model_frames(str(clip))))
    assert [r.frame for r in results] == list(range(24))
    assert [r.label for r in results] == offline_labels.tolist()
    np.testing.assert_allclose(np.stack([r.divergences for r in results]), offline_div, atol=1e-9)
    # The typical frames themselves are at zero divergence from their own profile.
    assert results[0].label == 0 and results[23].label == 2
    assert all(r.label_ms > 0 and r.wait_ms >= 0 for r in results)


def test_smoothed_centroid_labels_online_equal_offline_half_a_window_late(clip: Path, model) -> None:
    from annotator.method.labelling import centroid_distances, smooth_over_time

    frames = np.stack(list(file_model_frames(str(clip))))
    z = embed_frames(model, frames, precision="fp32", mirror_average=True)
    centroids = z[[0, 12, 23]].astype(np.float64)
    offline = smooth_over_time(centroid_distances(z, centroids), 5)
    labeler = OnlineLabeler(model, z, np.full((3, BINS), 1 / BINS), BINS, precision="fp32", rule="centroid",
                            centroids=centroids, mirror_average=True)
    seen = []

    def frames_seen():
        for k, f in enumerate(file_model_frames(str(clip))):
            seen.append(k)
            yield f

    results = []
    for r in label_stream(labeler, frames_seen(), window=5):
        assert r.frame == len(results) and seen[-1] == min(r.frame + 2, 23)  # two frames late, then the tail
        results.append(r)
    assert [r.label for r in results] == np.argmin(offline, axis=1).tolist()
    np.testing.assert_allclose(np.stack([r.divergences for r in results]), offline, atol=1e-6)
    with pytest.raises(OnlineError, match="centroid rule needs"):
        OnlineLabeler(model, z, np.full((3, BINS), 1 / BINS), BINS, rule="centroid")


def test_summary_of_latencies() -> None:
    results = [OnlineLabel(i, 0, np.zeros(1), wait_ms=1.0, label_ms=float(i + 1)) for i in range(20)]
    s = summarize(results, seconds=2.0)
    assert (s.frames, s.fps) == (20, 10.0)
    assert s.label_ms_p50 == pytest.approx(10.5)
    assert s.label_ms_p95 == pytest.approx(19.05)
    assert s.wait_ms_p50 == 1.0
    assert summarize([], 1.0).frames == 0


def test_labeler_checks_its_inputs(model) -> None:
    z = np.zeros((5, 16), np.float32)
    with pytest.raises(OnlineError, match="dimension 8 but the encoder embeds to 16"):
        OnlineLabeler(model, np.zeros((5, 8), np.float32), np.full((3, BINS), 0.1), BINS)
    with pytest.raises(OnlineError, match=r"expected \(C, 200\) SCPs"):
        OnlineLabeler(model, z, np.full((3, 7), 0.1), BINS)
    with pytest.raises(OnlineError, match="training video"):
        OnlineLabeler(model, np.zeros((0, 16), np.float32), np.full((3, BINS), 0.1), BINS)


def test_unreadable_sources_are_named(tmp_path: Path) -> None:
    with pytest.raises(OnlineError, match="nope.mp4"):
        next(model_frames_of(str(tmp_path / "nope.mp4")))
    with pytest.raises(OnlineError, match="camera 97"):
        next(model_frames_of("97"))
