"""The frame cache: frame-exact, never seeks, complete-or-absent, rebuilt on change; real clips."""

from __future__ import annotations

import fractions
import io
import json
import os
import re
import sys
import threading
import time
import tracemalloc
from pathlib import Path

import av
import cv2
import numpy as np
import pytest

from annotator.media import framecache
from annotator.media.framecache import CACHE_FORMAT_VERSION, FrameIndexError, TqdmProgress, build_cache, open_cache
from annotator.media.video import (
    I420,
    ChunkMismatch,
    DecodeChunk,
    FrameSource,
    VideoError,
    chunks_from_timestamps,
    downscale,
    fingerprint,
    open_source,
    plan_decode_chunks,
    rgb_from_i420,
)
from tests.test_video import (
    H,
    W,
    NoSeekContainer,
    barcode_frame,
    forbid_seeking,
    opencv_seek_reads,
    read_barcode,
    write_barcode_video,
    write_image,
    write_vfr_barcode_video,
)

N = 300


@pytest.fixture(scope="module")
def long_gop_video(tmp_path_factory) -> Path:
    return write_barcode_video(tmp_path_factory.mktemp("video") / "long_gop.mp4", N)


@pytest.fixture(scope="module")
def built(long_gop_video, tmp_path_factory) -> framecache.FrameCache:
    return build_cache(open_source(long_gop_video), tmp_path_factory.mktemp("cache"), model_size=64)


def test_every_cached_frame_shows_its_own_index(built):
    assert (built.n_frames, built.fps, built.display_size, built.model_size) == (N, 30.0, (W, H), 64)
    model = built.model_frames
    assert (model.shape, model.dtype.name) == ((N, 64, 64, 3), "uint8")
    assert [read_barcode(built.display_frame(k)) for k in range(N)] == list(range(N))
    assert [read_barcode(model[k]) for k in range(N)] == list(range(N))
    assert built.display_frame(7).shape == (H, W, 3)
    assert built.display_jpeg(0)[:2] == b"\xff\xd8" and built.display_jpeg(N - 1)[-2:] == b"\xff\xd9"


def test_meta_json_records_the_build(built, long_gop_video):
    meta = json.loads((built.path / "meta.json").read_text())
    assert built.path.name == fingerprint(long_gop_video) == meta["fingerprint"]
    assert {k: meta[k] for k in ("version", "n_frames", "fps", "fps_origin", "source_kind", "source_name")} == {
        "version": CACHE_FORMAT_VERSION,
        "n_frames": N,
        "fps": 30.0,
        "fps_origin": "container",
        "source_kind": "video",
        "source_name": "long_gop.mp4",
    }
    assert (meta["display_width"], meta["display_height"], meta["model_size"]) == (W, H, 64)
    assert sorted(p.name for p in built.path.iterdir()) == [
        "display.bin",
        "display_index.npy",
        "meta.json",
        "model.npy",
        "times.npy",
    ]
    offsets = np.load(built.path / "display_index.npy")
    assert offsets.shape == (N + 1,) and offsets[0] == 0
    assert offsets[-1] == (built.path / "display.bin").stat().st_size == meta["display_bytes"]


def test_model_npy_is_a_plain_npy_file(built):
    loaded = np.load(built.path / "model.npy")
    assert loaded.shape == (N, 64, 64, 3)
    np.testing.assert_array_equal(loaded[123], built.model_frames[123])
    assert len(framecache._npy_header(10**12, 224)) == 128


def test_model_frames_come_from_the_display_frames_when_those_cover_them(built, long_gop_video):
    assert framecache._model_from_display((640, 360), 224)
    assert framecache._model_from_display((W, H), 64) and not framecache._model_from_display((W, H), 224)
    # built: display 320x192, model 64, so each model frame is the display frame's planes scaled
    # down and converted; iter_model_frames (online labelling) gives the same pixels.
    online = framecache.iter_model_frames(open_source(long_gop_video), (W, H), 64)
    for k, (planes,) in enumerate(open_source(long_gop_video).iter_resized([(W, H)], formats=["i420"])):
        np.testing.assert_array_equal(built.model_frames[k], rgb_from_i420(planes, (64, 64)))
        np.testing.assert_array_equal(built.model_frames[k], next(online))
        # ... and barely differs from scaling the display RGB instead
        rgb_way = downscale(rgb_from_i420(planes, (W, H)), (64, 64)).astype(int)
        assert np.abs(built.model_frames[k] - rgb_way).mean() < 2.0
        if k == 3:
            break


def test_display_jpeg_from_planes_matches_a_jpeg_of_the_rgb_frame(built, long_gop_video):
    # The planes are range-expanded into the JPEG: its colours are those of the RGB frame.
    (display_rgb,) = next(open_source(long_gop_video).iter_resized([(W, H)]))
    shown = built.display_frame(0).astype(int)
    via_rgb = cv2.imdecode(cv2.imencode(".jpg", cv2.cvtColor(display_rgb, cv2.COLOR_RGB2BGR))[1], cv2.IMREAD_COLOR)
    via_rgb = cv2.cvtColor(via_rgb, cv2.COLOR_BGR2RGB).astype(int)
    assert abs(shown.mean() - display_rgb.mean()) < 1.0  # no washed-out limited range
    assert np.abs(shown - display_rgb).mean() <= np.abs(via_rgb - display_rgb).mean() + 1.0



def test_range_expansion_is_the_formula_for_every_byte():
    # The single SIMD pass must give exactly the rounded, clipped BT.601 expansion.
    x = np.arange(256, dtype=np.uint8)
    y, u, v = framecache._full_range_planes(I420(x.reshape(16, 16), x.reshape(16, 16), x.reshape(16, 16)))
    want_y = np.clip(np.round((x.astype(float) - 16) * 255 / 219), 0, 255)
    want_c = np.clip(np.round((x.astype(float) - 128) * 255 / 224 + 128), 0, 255)
    np.testing.assert_array_equal(y.ravel(), want_y)
    np.testing.assert_array_equal(u.ravel(), want_c)
    np.testing.assert_array_equal(v.ravel(), want_c)


def test_model_frames_larger_than_the_display_come_from_the_source(long_gop_video, tmp_path):
    cache = build_cache(open_source(long_gop_video), tmp_path, display_size=(160, 96), model_size=128)
    (expected,) = next(open_source(long_gop_video).iter_resized([(128, 128)]))
    np.testing.assert_array_equal(cache.model_frames[0], expected)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread niceness is Linux's")
def test_the_worker_thread_runs_at_a_lower_priority(long_gop_video, tmp_path, monkeypatch):
    seen = []
    encode = framecache._encode_jpeg

    def recording(image, quality):
        seen.append(os.getpriority(os.PRIO_PROCESS, threading.get_native_id()))
        return encode(image, quality)

    monkeypatch.setattr(framecache, "_encode_jpeg", recording)
    build_cache(open_source(long_gop_video), tmp_path, model_size=16, workers=1)
    mine = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    assert set(seen) == {min(19, mine + framecache._WORKER_NICE)} and len(seen) == N
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == mine  # this thread untouched


def test_build_and_scrubbing_never_seek_and_scrubbing_never_touches_the_codec(tmp_path, monkeypatch):
    video = write_barcode_video(tmp_path / "drive.mp4", 260)  # past the first 250-frame GOP
    opened = forbid_seeking(monkeypatch)
    cache = build_cache(open_source(video), tmp_path / "cache", model_size=32, workers=1)
    assert opened, "the build should have decoded through the guarded av.open"
    video.unlink()  # the video is gone while we scrub

    def no_codec(*args, **kwargs):
        raise AssertionError("scrubbing opened a video")

    monkeypatch.setattr("av.open", no_codec)
    reopened = open_cache(tmp_path / "cache", cache.fingerprint)
    order = np.random.default_rng(1).permutation(260)
    assert [read_barcode(reopened.display_frame(int(k))) for k in order] == order.tolist()


def test_cache_is_exact_where_opencv_seeking_is_wrong(tmp_path):
    path = write_vfr_barcode_video(tmp_path / "vfr.mp4", N)
    probe = [30, 150, 283, 290]
    opencv = opencv_seek_reads(path, probe)
    assert any(opencv[k] != k for k in probe), opencv
    cache = build_cache(open_source(path), tmp_path / "cache", model_size=32)
    assert {k: read_barcode(cache.display_frame(k)) for k in probe} == {k: k for k in probe}
    assert cache.n_frames == N


def test_build_memory_does_not_grow_with_the_video(long_gop_video, tmp_path):
    # 300 frames at 224 are 45 MB of model frames (plus 55 MB of display frames): none of it
    # may be held; only the few frames in flight to the JPEG worker are.
    tracemalloc.start()
    try:
        cache = build_cache(open_source(long_gop_video), tmp_path, model_size=224)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert cache.model_frames.shape == (N, 224, 224, 3)
    assert peak < 12e6, f"peak traced memory {peak / 1e6:.1f} MB"


def test_progress_reports_every_frame_then_the_true_total(long_gop_video, tmp_path):
    calls = []
    build_cache(open_source(long_gop_video), tmp_path, model_size=16, progress=lambda d, t: calls.append((d, t)), workers=1)
    assert calls == [(k, N) for k in range(1, N + 1)] + [(N, N)]


def test_chunked_progress_counts_up_to_the_planned_total(tmp_path, monkeypatch):
    video = write_barcode_video(tmp_path / "drive.mp4", N, gop=30)
    monkeypatch.setattr(framecache, "_CHUNK_PROGRESS_SECONDS", 0.001)  # so the waits report too
    calls = []
    cache = build_cache(open_source(video), tmp_path / "cache", model_size=16, progress=lambda d, t: calls.append((d, t)), workers=2)
    assert cache.meta.decode == "chunked"
    done = [d for d, _ in calls]
    assert {t for _, t in calls} == {N} and done == sorted(done) and calls[-1] == (N, N)
    assert len(set(done)) > 3  # more than one report per chunk's end


def test_progress_with_a_wrong_estimate_ends_on_the_true_count(long_gop_video, tmp_path):
    src = open_source(long_gop_video)
    src = FrameSource(**{**src.__dict__, "frame_count_hint": 100})  # a container that undercounts
    calls = []
    build_cache(src, tmp_path, model_size=16, progress=lambda d, t: calls.append((d, t)), workers=1)
    assert calls[:2] == [(1, 100), (2, 100)]
    assert calls[150] == (151, 151)
    assert calls[-1] == (N, N) and len(calls) == N + 1


def test_tqdm_progress_bar(long_gop_video, tmp_path):
    out = io.StringIO()
    with TqdmProgress("caching", file=out, mininterval=0) as bar:
        build_cache(open_source(long_gop_video), tmp_path, model_size=16, progress=bar)
        assert (bar._bar.n, bar._bar.total) == (N, N)
    assert "caching" in out.getvalue() and f"{N}/{N}" in out.getvalue()


def test_complete_cache_is_reused_without_decoding(built, long_gop_video, monkeypatch):
    def no_decode(self, *args, **kwargs):
        raise AssertionError("decoded again")

    monkeypatch.setattr(FrameSource, "iter_resized", no_decode)
    monkeypatch.setattr(FrameSource, "iter_chunk", no_decode)
    again = build_cache(open_source(long_gop_video), built.path.parent, model_size=64)
    assert (again.path, again.n_frames) == (built.path, N)


def test_new_fps_updates_the_cache_without_decoding(tmp_path, monkeypatch):
    frames = tmp_path / "frames"
    frames.mkdir()
    for k in range(3):
        write_image(frames / f"{k}.png", k)
    first = build_cache(open_source(frames), tmp_path / "cache", model_size=16)
    assert (first.fps, first.meta.fps_origin) == (10.0, "default")

    def no_decode(self, *args, **kwargs):
        raise AssertionError("decoded again")

    monkeypatch.setattr(FrameSource, "iter_resized", no_decode)
    again = build_cache(open_source(frames, fps=2), tmp_path / "cache", model_size=16)
    assert (again.path, again.fps, again.meta.fps_origin, again.n_frames) == (first.path, 2.0, "given", 3)
    assert open_cache(tmp_path / "cache", first.fingerprint).fps == 2.0


def test_other_sizes_rebuild_in_place(long_gop_video, tmp_path):
    src = open_source(long_gop_video)
    first = build_cache(src, tmp_path, display_size=(160, 160), model_size=16)
    assert first.display_size == (160, 96)
    second = build_cache(src, tmp_path, model_size=24)
    assert second.path == first.path
    assert (second.display_size, second.model_frames.shape) == ((W, H), (N, 24, 24, 3))
    assert [p.name for p in tmp_path.iterdir()] == [first.path.name]  # no partial or old folders left


def test_changed_video_gets_a_new_cache(tmp_path):
    path = write_barcode_video(tmp_path / "drive.mp4", 40)
    old = build_cache(open_source(path), tmp_path / "cache", model_size=16)
    write_barcode_video(path, 50, first=500)  # same name, new content
    new = build_cache(open_source(path), tmp_path / "cache", model_size=16)
    assert new.fingerprint != old.fingerprint
    assert new.n_frames == 50
    assert [read_barcode(new.display_frame(k)) for k in (0, 49)] == [500, 549]
    assert open_cache(tmp_path / "cache", fingerprint(path)).n_frames == 50


def test_video_changed_after_opening_is_refused(tmp_path):
    path = write_barcode_video(tmp_path / "drive.mp4", 20)
    src = open_source(path)
    write_barcode_video(path, 20, first=100)
    with pytest.raises(VideoError, match=r"drive\.mp4: changed since it was opened; open it again"):
        build_cache(src, tmp_path / "cache", model_size=16)
    assert list((tmp_path / "cache").iterdir()) == []


def test_missing_cache_is_none(tmp_path):
    assert open_cache(tmp_path, "0" * 32) is None
    assert open_cache(tmp_path / "not-created-yet", "0" * 32) is None


@pytest.mark.parametrize("bad", ["../escape", "ABCDEF" * 6, "", "0" * 31, "0" * 32 + "\n"])
def test_malformed_fingerprint(tmp_path, bad):
    with pytest.raises(ValueError, match="fingerprint must be 32 lowercase hex digits"):
        open_cache(tmp_path, bad)


def _damage(directory: Path, how: str) -> None:
    if how == "no meta":
        (directory / "meta.json").unlink()
    elif how == "garbled meta":
        (directory / "meta.json").write_text("{not json")
    elif how == "other version":
        meta = json.loads((directory / "meta.json").read_text())
        (directory / "meta.json").write_text(json.dumps({**meta, "version": CACHE_FORMAT_VERSION + 1}))
    elif how == "truncated model":
        with open(directory / "model.npy", "r+b") as f:
            f.truncate(os.path.getsize(directory / "model.npy") - 100)
    elif how == "truncated display":
        with open(directory / "display.bin", "r+b") as f:
            f.truncate(1000)
    elif how == "no index":
        (directory / "display_index.npy").unlink()


@pytest.mark.parametrize(
    "how", ["no meta", "garbled meta", "other version", "truncated model", "truncated display", "no index"]
)
def test_incomplete_cache_is_ignored_and_rebuilt(tmp_path, how):
    path = write_barcode_video(tmp_path / "v.mp4", 30)
    cache = build_cache(open_source(path), tmp_path / "cache", model_size=16)
    cache.close()
    _damage(cache.path, how)
    assert open_cache(tmp_path / "cache", cache.fingerprint) is None
    rebuilt = build_cache(open_source(path), tmp_path / "cache", model_size=16)
    assert rebuilt.n_frames == 30 and read_barcode(rebuilt.display_frame(29)) == 29


@pytest.mark.parametrize("workers", [1, 2])
def test_interrupted_build_leaves_nothing_that_opens(short_gop_video, tmp_path, workers, monkeypatch):
    monkeypatch.setattr(framecache, "_CHUNK_PROGRESS_SECONDS", 0.001)

    def interrupt(done, total):
        if 0 < done < N:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        build_cache(open_source(short_gop_video), tmp_path, model_size=16, progress=interrupt, workers=workers)
    assert list(tmp_path.iterdir()) == []
    assert open_cache(tmp_path, fingerprint(short_gop_video)) is None


def test_partial_folders_of_dead_builds_are_removed(long_gop_video, tmp_path):
    fp = fingerprint(long_gop_video)
    dead = tmp_path / f".{fp}.partial-999999999-abcd"  # no such pid
    dead_old = tmp_path / f".{fp}.old-999999999-abcd"  # a replaced cache whose removal was cut short
    alive = tmp_path / f".{fp}.partial-{os.getpid()}-beef"  # a build running in this process
    for d in (dead, dead_old, alive):
        d.mkdir()
        (d / "display.bin").write_bytes(b"half")
    build_cache(open_source(long_gop_video), tmp_path, model_size=16)
    assert (dead.exists(), dead_old.exists(), alive.exists()) == (False, False, True)


def test_frame_index_errors(built):
    for bad, message in [
        (-1, r"frame -1 is outside the video \(0..299\)"),
        (N, r"frame 300 is outside the video \(0..299\)"),
        ("3", r"frame index must be an integer, got '3'"),
        (2.0, r"frame index must be an integer, got 2.0"),
        (True, r"frame index must be an integer, got True"),
    ]:
        for read in (built.display_jpeg, built.display_frame):
            with pytest.raises(FrameIndexError, match=message):
                read(bad)
    assert issubclass(FrameIndexError, IndexError) and issubclass(FrameIndexError, ValueError)
    assert read_barcode(built.display_frame(np.int64(5))) == 5


def test_bad_sizes(long_gop_video, tmp_path):
    src = open_source(long_gop_video)
    with pytest.raises(ValueError, match="model_size must be an integer >= 2, got 0"):
        build_cache(src, tmp_path, model_size=0)
    with pytest.raises(ValueError, match="jpeg_quality must be 1..100, got 0"):
        build_cache(src, tmp_path, jpeg_quality=0)
    with pytest.raises(ValueError, match="size box must be at least 2x2"):
        build_cache(src, tmp_path, display_size=(0, 0))


def test_image_folder_cache_follows_name_order(tmp_path):
    frames = tmp_path / "frames"
    frames.mkdir()
    for k in (3, 1, 20, 2, 10):
        write_image(frames / f"img{k}.png", k, size=(400, 300))
    cache = build_cache(open_source(frames, fps=2), tmp_path / "cache", model_size=32)
    assert (cache.n_frames, cache.fps) == (5, 2.0)
    assert cache.display_size == (400, 300)  # 400x300 fits the 640x360 box: never upscaled
    assert [read_barcode(cache.display_frame(k)) for k in range(5)] == [1, 2, 3, 10, 20]
    assert [read_barcode(cache.model_frames[k]) for k in range(5)] == [1, 2, 3, 10, 20]
    assert cache.meta.source_kind == "images" and cache.meta.fps_origin == "given"


def test_failing_source_leaves_no_cache(tmp_path):
    frames = tmp_path / "frames"
    frames.mkdir()
    write_image(frames / "a.png", 0)
    (frames / "b.png").write_bytes(b"\x89PNG broken")
    with pytest.raises(VideoError, match=r"b\.png: not a readable image"):
        build_cache(open_source(frames), tmp_path / "cache")
    assert list((tmp_path / "cache").iterdir()) == []


def test_display_frame_is_close_to_the_source(tmp_path):
    rng = np.random.default_rng(0)
    smooth = cv2.GaussianBlur(rng.integers(0, 256, (H, W, 3), dtype=np.uint8), (0, 0), 3)
    frames = tmp_path / "frames"
    frames.mkdir()
    cv2.imwrite(str(frames / "0.png"), cv2.cvtColor(smooth, cv2.COLOR_RGB2BGR))
    cache = build_cache(open_source(frames), tmp_path / "cache", model_size=16)
    assert np.abs(cache.display_frame(0).astype(int) - smooth).mean() < 2.0


# --- real clips -----------------------------------------------------------------------------


def shared_data_dir() -> Path:
    """The shared real footage: $SCENEMARK_SHARED_DATA, else ../shared/data beside the repository."""
    override = os.environ.get("SCENEMARK_SHARED_DATA")
    return Path(override) if override else Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def readme_frame_counts(data: Path) -> dict[Path, int]:
    """Every video file and image folder the data README's tables list, with its frame count."""
    counts = {}
    for line in (data / "README.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) < 4 or not cells[0].startswith("`"):
            continue
        name, frames = cells[0].strip("`"), re.match(r"(\d+)", cells[3])
        if frames is None or not (name.endswith(".mp4") or name.endswith("/")):
            continue
        for path in sorted(data.glob(name.rstrip("/").replace("NNNNNN", "[0-9]" * 6))):
            counts[path] = int(frames.group(1))
    return counts


@pytest.mark.realdata
def test_real_clips_ingest_with_the_readme_frame_counts(tmp_path):
    data = shared_data_dir()
    if not (data / "README.md").is_file():
        pytest.skip(f"shared real footage not found at {data} (set SCENEMARK_SHARED_DATA to its folder)")
    expected = readme_frame_counts(data)
    on_disk = set(data.glob("*/*.mp4")) | {p for p in data.glob("nuscenes/*") if p.is_dir()}
    assert set(expected) == on_disk, "every clip on disk should have a README row"
    by_folder = {}
    for path, frames in expected.items():
        by_folder.setdefault(path.parent.name, []).append(frames)
    assert {k: sorted(set(v)) for k, v in by_folder.items()} == {
        "dad": [100],
        "udacity": [38, 221],
        "nuscenes": [99, 100],
        "metadrive": [711],
    }
    seen = {}
    for path in expected:
        cache = build_cache(open_source(path, fps=2 if path.is_dir() else None), tmp_path, model_size=32)
        assert cache.model_frames.shape == (cache.n_frames, 32, 32, 3)
        assert cache.display_frame(cache.n_frames - 1).shape[:2] == (cache.display_size[1], cache.display_size[0])
        seen[path] = cache.n_frames
        cache.close()
    assert seen == expected


def test_variable_frame_rate_timestamps_are_kept_per_frame(tmp_path: Path) -> None:
    from tests.test_video import write_vfr_barcode_video

    path = write_vfr_barcode_video(tmp_path / "vfr.mp4", 90)
    cache = build_cache(open_source(path), tmp_path / "cache")
    # Runs of 30 frames alternate 1 and 3 ticks (1/30 s) apart.
    expected = np.cumsum([0] + [1 if (k // 30) % 2 == 0 else 3 for k in range(89)]) / 30
    np.testing.assert_allclose(cache.times, expected, atol=1e-6)
    assert cache.time_of(31) == pytest.approx(expected[31])
    assert (tmp_path / "cache" / cache.fingerprint / "times.npy").exists()


def test_image_folder_times_follow_the_given_fps(tmp_path: Path) -> None:
    folder = tmp_path / "imgs"
    folder.mkdir()
    for k in range(4):
        cv2.imwrite(str(folder / f"{k:03d}.png"), np.full((36, 64, 3), k * 40, np.uint8))
    cache = build_cache(open_source(folder, fps=4), tmp_path / "cache")
    np.testing.assert_allclose(cache.times, [0, 0.25, 0.5, 0.75])


def test_write_behind_syncs_while_building_and_a_failed_sync_fails_the_build(long_gop_video, tmp_path, monkeypatch):
    synced = []
    monkeypatch.setattr(framecache, "_WRITEBACK_BYTES", 64 << 10)
    monkeypatch.setattr(framecache, "_datasync", lambda fd: synced.append(fd))
    cache = build_cache(open_source(long_gop_video), tmp_path / "ok", model_size=64)
    assert cache.n_frames == N and len(synced) >= 2  # started during the decode, not only at the end

    def full_disk(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(framecache, "_datasync", full_disk)
    with pytest.raises(OSError, match="No space left"):
        build_cache(open_source(long_gop_video), tmp_path / "full", model_size=64)
    assert not list((tmp_path / "full").iterdir())  # the partial folder is gone, nothing opens


# ----------------------------------------------------------------------------- chunked decode


def _cache_files(cache: framecache.FrameCache) -> dict[str, bytes]:
    return {name: (cache.path / name).read_bytes() for name in ("display.bin", "display_index.npy", "model.npy", "times.npy")}


@pytest.fixture(scope="module")
def short_gop_video(tmp_path_factory) -> Path:
    # Keyframes every 30 frames, B-frames (x264's default), so chunks start at 120, 240 and the
    # decoder reorders across every cut.
    return write_barcode_video(tmp_path_factory.mktemp("video") / "short_gop.mp4", N, gop=30)


@pytest.mark.parametrize("model_size", [64, 224])  # from the display frame, and from the source
def test_chunked_build_writes_the_same_bytes_as_the_sequential_one(short_gop_video, tmp_path, model_size):
    source = open_source(short_gop_video)
    chunks = plan_decode_chunks(source, framecache._CHUNK_FRAMES)
    assert [(c.first_frame, c.n_frames) for c in chunks] == [(0, 120), (120, 120), (240, 60)]
    sequential = build_cache(source, tmp_path / "seq", model_size=model_size, workers=1)
    chunked = build_cache(source, tmp_path / "chunked", model_size=model_size, workers=2)
    assert (sequential.meta.decode, sequential.meta.decode_workers) == ("sequential", 1)
    assert (chunked.meta.decode, chunked.meta.decode_workers) == ("chunked", 2)
    assert _cache_files(chunked) == _cache_files(sequential)
    assert sorted(p.name for p in chunked.path.iterdir()) == sorted(p.name for p in sequential.path.iterdir())
    assert [read_barcode(chunked.display_frame(k)) for k in range(N)] == list(range(N))


def test_the_last_chunk_is_encoded_by_the_thread_that_has_no_chunk_left(short_gop_video, tmp_path, monkeypatch):
    # Chunks of 120, 120 and 60 frames on two threads: once the first two are done, the thread
    # left without a chunk encodes the frames the last chunk decodes.
    source = open_source(short_gop_video)
    sequential = build_cache(source, tmp_path / "seq", model_size=32, workers=1)
    real_iter, real_job = FrameSource.iter_chunk, framecache._frame_job
    ended = {0: threading.Event(), 120: threading.Event()}

    def last_chunk_after_the_others(self, chunk, sizes, formats=None):
        if chunk.first_frame in ended:
            yield from real_iter(self, chunk, sizes, formats)
            ended[chunk.first_frame].set()
            return
        for event in ended.values():
            event.wait(10)
        for item in real_iter(self, chunk, sizes, formats):
            time.sleep(0.005)  # a slow decode: the tail is what the helper is for
            yield item

    encoded_on: list[str] = []

    def recording_job(*args):
        encoded_on.append(threading.current_thread().name)
        return real_job(*args)

    monkeypatch.setattr(FrameSource, "iter_chunk", last_chunk_after_the_others)
    monkeypatch.setattr(framecache, "_frame_job", recording_job)
    chunked = build_cache(source, tmp_path / "chunked", model_size=32, workers=2)
    assert chunked.meta.decode == "chunked"
    assert _cache_files(chunked) == _cache_files(sequential)
    helped = sum(name.startswith("cache-help") for name in encoded_on)
    assert len(encoded_on) == N and 0 < helped <= 60


def test_opencv_runs_on_one_thread_while_a_cache_builds_and_is_restored_after(short_gop_video, tmp_path, monkeypatch):
    seen: set[int] = set()
    real_job = framecache._frame_job
    monkeypatch.setattr(framecache, "_frame_job", lambda *args: (seen.add(cv2.getNumThreads()), real_job(*args))[1])
    before = cv2.getNumThreads()
    cv2.setNumThreads(3)
    try:
        build_cache(open_source(short_gop_video), tmp_path / "chunked", model_size=32, workers=2)
        build_cache(open_source(short_gop_video), tmp_path / "seq", model_size=32, workers=1)
        assert seen == {1} and cv2.getNumThreads() == 3
        with framecache._opencv_single_threaded():  # builds that overlap: the last one out restores
            with framecache._opencv_single_threaded():
                assert cv2.getNumThreads() == 1
            assert cv2.getNumThreads() == 1
        assert cv2.getNumThreads() == 3
        with pytest.raises(RuntimeError), framecache._opencv_single_threaded():
            raise RuntimeError("a failed build")
        assert cv2.getNumThreads() == 3
    finally:
        cv2.setNumThreads(before)


def test_chunked_build_keeps_variable_frame_rate_times(tmp_path, monkeypatch):
    path = write_vfr_barcode_video(tmp_path / "vfr.mp4", N)
    source = open_source(path)
    assert len(plan_decode_chunks(source, 30)) > 1  # x264's own keyframes (this writer sets no GOP)
    sequential = build_cache(source, tmp_path / "seq", model_size=16, workers=1)
    monkeypatch.setattr(framecache, "_CHUNK_FRAMES", 30)
    chunked = build_cache(source, tmp_path / "chunked", model_size=16, workers=2)
    assert chunked.meta.decode == "chunked"
    np.testing.assert_array_equal(chunked.times, sequential.times)
    assert _cache_files(chunked) == _cache_files(sequential)


def test_chunked_times_count_from_the_first_frame_when_the_stream_starts_later(tmp_path, monkeypatch):
    path = tmp_path / "offset.mp4"
    with av.open(str(path), "w") as container:  # the first frame is shown at 1.5 s of stream time
        stream = container.add_stream("libx264", rate=30)
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        stream.options = {"g": "30", "keyint_min": "30", "sc_threshold": "0"}
        for k in range(100):
            frame = av.VideoFrame.from_ndarray(barcode_frame(k), format="rgb24")
            frame.pts, frame.time_base = 45 + k, fractions.Fraction(1, 30)
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    monkeypatch.setattr(framecache, "_CHUNK_FRAMES", 30)
    source = open_source(path)
    assert plan_decode_chunks(source, 30)[0].pts[0] > 0
    sequential = build_cache(source, tmp_path / "seq", model_size=16, workers=1)
    chunked = build_cache(source, tmp_path / "chunked", model_size=16, workers=2)
    assert chunked.meta.decode == "chunked"
    np.testing.assert_allclose(chunked.times, np.arange(100) / 30)
    assert _cache_files(chunked) == _cache_files(sequential)


def test_a_chunk_that_differs_from_its_plan_falls_back_to_the_sequential_decode(short_gop_video, tmp_path, monkeypatch, caplog):
    sequential = build_cache(open_source(short_gop_video), tmp_path / "seq", model_size=32, workers=1)
    real = FrameSource.iter_chunk

    def second_chunk_drops_a_frame(self, chunk, sizes, formats=None):
        for k, item in enumerate(real(self, chunk, sizes, formats)):
            if chunk.first_frame == 120 and k == 5:
                raise ChunkMismatch("a frame the plan expects did not come")
            yield item

    monkeypatch.setattr(FrameSource, "iter_chunk", second_chunk_drops_a_frame)
    with caplog.at_level("INFO", logger="annotator.media.framecache"):
        fallen_back = build_cache(open_source(short_gop_video), tmp_path / "chunked", model_size=32, workers=2)
    assert "chunked decode gave up (a frame the plan expects did not come)" in caplog.text
    assert (fallen_back.meta.decode, fallen_back.meta.decode_workers) == ("sequential", 1)
    assert _cache_files(fallen_back) == _cache_files(sequential)
    assert sorted(p.name for p in fallen_back.path.iterdir()) == sorted(p.name for p in sequential.path.iterdir())


def test_a_failing_chunk_fails_the_build_and_leaves_nothing(short_gop_video, tmp_path, monkeypatch):
    def broken_encoder(planes, quality):
        raise VideoError("a 320x192 frame could not be JPEG-encoded (test)")

    monkeypatch.setattr(framecache, "_encode_jpeg", broken_encoder)
    with pytest.raises(VideoError, match="could not be JPEG-encoded"):
        build_cache(open_source(short_gop_video), tmp_path / "cache", model_size=32, workers=2)
    assert not list((tmp_path / "cache").iterdir())


def test_chunked_build_seeks_only_to_its_keyframes(short_gop_video, tmp_path, monkeypatch):
    real_open = av.open
    seeks: list[int] = []

    class Recording(NoSeekContainer):
        def seek(self, offset, *args, **kwargs):
            seeks.append(offset)
            return self._container.seek(offset, *args, **kwargs)

    monkeypatch.setattr(av, "open", lambda *a, **k: Recording(real_open(*a, **k)))
    source = open_source(short_gop_video)
    chunks = plan_decode_chunks(source, framecache._CHUNK_FRAMES)
    build_cache(source, tmp_path, model_size=16, workers=2)
    assert sorted(seeks) == [c.pts[0] for c in chunks]


def test_iter_chunk_refuses_a_plan_the_decode_does_not_match(short_gop_video):
    source = open_source(short_gop_video)
    first, second, _ = plan_decode_chunks(source, framecache._CHUNK_FRAMES)
    frames = list(source.iter_chunk(second, [(W, H)]))
    assert len(frames) == 120 and [read_barcode(f) for _, (f,) in frames] == list(range(120, 240))
    one_missing = DecodeChunk(second.first_frame, second.pts[:7] + second.pts[8:], second.next_pts)
    with pytest.raises(ChunkMismatch, match=r"frame 127: pts"):
        list(source.iter_chunk(one_missing, [(W, H)]))
    one_too_many = DecodeChunk(second.first_frame, second.pts + (second.pts[-1] + 1,), second.next_pts)
    with pytest.raises(ChunkMismatch):
        list(source.iter_chunk(one_too_many, [(W, H)]))
    early_end = DecodeChunk(first.first_frame, first.pts[:-1], first.next_pts)  # the last frame left out
    with pytest.raises(ChunkMismatch, match="after the chunk's last"):
        list(source.iter_chunk(early_end, [(W, H)]))
    last = plan_decode_chunks(source, framecache._CHUNK_FRAMES)[-1]
    with pytest.raises(ChunkMismatch, match="after the chunk's last"):  # the video goes on past the plan
        list(source.iter_chunk(DecodeChunk(last.first_frame, last.pts[:-1], None), [(W, H)]))


def test_chunks_from_timestamps_cuts_at_keyframes():
    pts = [0, 3, 1, 2, 6, 4, 5, 9, 7, 8, 10, 11]  # decode order: B-frames come after their P-frame
    keys = [0, 4, 8]
    plan = chunks_from_timestamps(pts, keys, 3)
    assert plan == [DecodeChunk(0, (0, 1, 2, 3), 4), DecodeChunk(4, (4, 5, 6, 7), 8), DecodeChunk(8, (8, 9, 10, 11), None)]
    assert chunks_from_timestamps(pts, keys, 5) == [DecodeChunk(0, tuple(range(8)), 8), DecodeChunk(8, (8, 9, 10, 11))]
    assert chunks_from_timestamps(pts, keys, 9) is None  # one chunk: nothing to run side by side
    assert chunks_from_timestamps(pts, [4, 8], 3) is None  # the first frame is not a keyframe
    assert chunks_from_timestamps(pts + [5], keys, 3) is None  # a timestamp twice
    assert chunks_from_timestamps([], [], 3) is None


def test_no_plan_for_images_a_single_gop_or_an_unindexed_container(tmp_path, long_gop_video):
    folder = tmp_path / "frames"
    folder.mkdir()
    for k in range(3):
        write_image(folder / f"{k}.png", k)
    assert plan_decode_chunks(open_source(folder), 1) is None
    two = plan_decode_chunks(open_source(long_gop_video), framecache._CHUNK_FRAMES)  # keyframes at 0 and 250
    assert [(c.first_frame, c.n_frames) for c in two] == [(0, 250), (250, 50)] and two[0].next_pts == two[1].pts[0]
    single = write_barcode_video(tmp_path / "one_gop.mp4", 60, gop=250)
    assert plan_decode_chunks(open_source(single), 1) is None
    ts = tmp_path / "drive.ts"
    with av.open(str(long_gop_video)) as src, av.open(str(ts), "w", format="mpegts") as dst:
        out = dst.add_stream_from_template(src.streams.video[0])
        for packet in src.demux(src.streams.video[0]):
            if packet.size:
                packet.stream = out
                dst.mux(packet)
    assert plan_decode_chunks(open_source(ts), 1) is None
    cache = build_cache(open_source(ts), tmp_path / "cache", model_size=16, workers=2)
    assert cache.meta.decode == "sequential" and cache.n_frames == N


def test_without_pwrite_the_build_is_sequential(short_gop_video, tmp_path, monkeypatch):
    monkeypatch.delattr(os, "pwrite")  # as on Windows
    cache = build_cache(open_source(short_gop_video), tmp_path, model_size=16, workers=2)
    assert (cache.meta.decode, cache.n_frames) == ("sequential", N)


def test_workers_must_be_a_positive_integer(long_gop_video, tmp_path):
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="workers must be an integer >= 1 or None"):
            build_cache(open_source(long_gop_video), tmp_path, workers=bad)
    assert not list(tmp_path.iterdir())
