"""The frame cache: one sequential decode, then random access that never touches the codec.

Layout of ``cache_root/<fingerprint>/`` (the fingerprint is ``annotator.media.video.fingerprint``):

- ``display.bin``: the display-size JPEG of every frame, back to back. One file instead of one
  file a frame: a 20-minute drive is ~37,000 frames, which as files would strain directory
  listings, copies and inode counts, while an offset index makes frame k one ``mmap`` slice.
- ``display_index.npy``: int64 (N + 1,) byte offsets; frame k is ``display.bin[o[k]:o[k+1]]``.
- ``model.npy``: uint8 (N, S, S, 3) RGB at model resolution, for ``np.load(mmap_mode="r")``.
- ``meta.json``: frame count, fps, sizes, fingerprint; written last, so it marks completion.

Everything is first written into a hidden sibling folder ``.<fingerprint>.partial-<pid>-<tag>``
which is renamed to ``<fingerprint>`` only after ``meta.json`` is in it: a half-built cache (a
crash, Ctrl-C, a full disk) is never mistaken for a complete one, and ``open_cache`` ignores
the partial folders. A changed video has a new fingerprint, hence a new folder: its old cache is
never served for it.

The frame count is unknown until the decode ends. ``model.npy`` is therefore written as it
streams: a fixed-size .npy header with a placeholder shape, then frames appended one by one
(memory stays at the few frames in flight whatever the video's length), then the header
rewritten in place with the true count. No over-allocation to guess, no truncation, no second
copy of the data.

Each frame's display JPEG is encoded from the decoder's Y/U/V planes scaled to display size (no
RGB round trip), and its model frame is made from those planes (one small resize and one colour
conversion at model size) when the display frame covers the model size, as it does for the
defaults (640x360 and 224); otherwise the decoder scales model frames from the source.

Two ways to run that decode, with the same bytes as the result (the tests compare them):

- **chunked** (a video in MP4/MOV or Matroska with several keyframes, and more than one CPU):
  ``plan_decode_chunks`` cuts the video at keyframes from its packet timestamps, and one thread
  per CPU decodes a chunk at a time on one decoder thread of its own, encodes and writes it (model
  frames straight to their place in ``model.npy``, JPEGs to a part file that is appended to
  ``display.bin`` in frame order). Once fewer chunks are left than threads, the idle threads
  encode the frames the last chunks decode. A frame-threaded decoder spends a third more CPU a
  frame than a single-threaded one (2-core AMD EPYC: 2.7-3.2 against 2.2 ms at 720p), and on two cores
  the build is CPU-bound, so chunks are what make it keep up. Every chunk must give exactly the
  timestamps its plan expects; if one does not, the build starts again sequentially.
- **sequential** (anything else, or ``workers=1``): the decoding thread, with the decoder's own
  frame threads, only scales; a worker thread at a lower priority encodes and writes.
"""

from __future__ import annotations

import contextlib
import json
import logging
import mmap
import os
import re
import secrets
import shutil
import sys
import threading
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor, wait
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import simplejpeg

from ..core.atomic import pid_alive
from ..core.errors import ScenemarkError
from .video import (
    I420,
    ChunkMismatch,
    DecodeChunk,
    DecodeStats,
    FrameSource,
    Size,
    VideoError,
    fingerprint,
    fit_within,
    plan_decode_chunks,
    rgb_from_i420,
)

CACHE_FORMAT_VERSION = 1
DEFAULT_DISPLAY_BOX: Size = (640, 360)
DEFAULT_MODEL_SIZE = 224
DEFAULT_JPEG_QUALITY = 80  # ~50 kB at 640x360; scrubbing needs no more

DISPLAY_FILE = "display.bin"
INDEX_FILE = "display_index.npy"
MODEL_FILE = "model.npy"
META_FILE = "meta.json"
TIMES_FILE = "times.npy"  # (N,) float64 presentation seconds from the first frame

_NPY_HEADER_BYTES = 128  # magic + version + length + dict, padded: room for any frame count
# Frames the worker may lag behind the decode: ~0.85 MB each at 640x360 + 224^2 (~14 MB in all),
# so a burst of decoder work need not stall on the worker, nor the worker idle for want of frames.
_WORKER_QUEUE = 16
# The worker's niceness above the decoding thread's (Linux, per thread): the decoder's frame
# threads and the thread feeding them form a dependency chain that sets the pace, while the
# worker's frames can wait in the queue; at equal priority the scheduler keeps preempting the
# chain for the worker and the cores idle on the chain's waits. Measured on the 2-core machine
# (loaded, medians of 9 interleaved pairs): build / plain decode 0.46 without, 0.62 with this
# and the model frame made in the worker.
_WORKER_NICE = 5
# Write-behind: after every this many bytes a flusher thread fdatasyncs the files, so the kernel
# writes them out while the decode goes on and the closing fsync has little left to wait for
# (at 720p that fsync took ~4 % of the build's wall time when it found all ~400 MB dirty).
_WRITEBACK_BYTES = 32 << 20
_datasync = getattr(os, "fdatasync", os.fsync)  # macOS has no fdatasync
# A chunk is at least this many frames (and whole GOPs): enough that opening and seeking a
# decoder per chunk costs nothing to speak of, few enough that the last chunks balance across
# the threads.
_CHUNK_FRAMES = 120
# How often the main thread reports progress while it waits for the oldest chunk (seconds).
_CHUNK_PROGRESS_SECONDS = 0.1
_FINGERPRINT_RE = re.compile(r"[0-9a-f]{32}")
_log = logging.getLogger(__name__)
# JFIF's YCbCr is full range (0-255); video's and I420's is limited (Y 16-235, Cb/Cr 16-240).
# Decoded planes are expanded to full range so they go into the JPEG as they are, with no detour
# through RGB (BT.601 is JFIF's matrix too, so only the range differs). The expansion is
# round(clip((x - 16) * 255 / 219)) for Y and round(clip((x - 128) * 255 / 224 + 128)) for
# Cb/Cr, done as one SIMD pass, x * alpha + beta with rounding and saturation, after x is raised
# to at least 16 (the pass takes absolute values, so inputs below 16 must not go negative);
# tests check it against the formula for all 256 inputs. Measured on 640x360 planes (2-core AMD
# EPYC, AVX2 only, no AMX): 0.07 ms a frame against 0.14 ms for a lookup table.
_Y_ALPHA, _Y_BETA = 255 / 219, -16 * 255 / 219
_C_ALPHA, _C_BETA = 255 / 224, 128 - 128 * 255 / 224

ProgressCallback = Callable[[int, "int | None"], None]
"""Called as ``progress(frames_done, total_estimate)``; the estimate may be None or wrong, and
the last call is ``progress(n, n)`` with the true count."""


class FrameIndexError(ScenemarkError, IndexError, ValueError):
    """A frame index outside ``0 .. n_frames - 1`` (or not an integer)."""


@dataclass(frozen=True)
class CacheMeta:
    """What ``meta.json`` records about a complete cache."""

    version: int
    fingerprint: str
    source_name: str
    source_path: str
    source_kind: str
    n_frames: int
    fps: float
    fps_origin: str
    source_width: int
    source_height: int
    display_width: int
    display_height: int
    model_size: int
    jpeg_quality: int
    display_bytes: int
    skipped_packets: int
    build_seconds: float
    # How the frames were decoded: "chunked" by several threads from keyframes, or "sequential"
    # (also what a cache written before chunking existed reads as).
    decode: str = "sequential"
    decode_workers: int = 1


class FrameCache:
    """Random access to a complete cache's frames: JPEG bytes, RGB arrays, the model array."""

    def __init__(self, path: Path, meta: CacheMeta, offsets: np.ndarray, model: np.memmap):
        self.path = path  # the cache folder, cache_root/<fingerprint>
        self.meta = meta
        self._offsets = offsets
        self._model = model
        self._times: np.ndarray | None = None  # loaded on first use
        with open(path / DISPLAY_FILE, "rb") as f:
            self._display = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)

    @property
    def n_frames(self) -> int:
        """The number of frames the sequential decode produced."""
        return self.meta.n_frames

    @property
    def fps(self) -> float:
        """Frames per second (see ``FrameSource.fps_origin`` via ``meta.fps_origin``)."""
        return self.meta.fps

    @property
    def fingerprint(self) -> str:
        """The source's fingerprint, also this cache's folder name."""
        return self.meta.fingerprint

    @property
    def width(self) -> int:
        """Width of the source's frames (before any scaling)."""
        return self.meta.source_width

    @property
    def height(self) -> int:
        """Height of the source's frames (before any scaling)."""
        return self.meta.source_height

    @property
    def display_size(self) -> Size:
        """(width, height) of the display frames."""
        return self.meta.display_width, self.meta.display_height

    @property
    def model_size(self) -> int:
        """Side of the square model frames."""
        return self.meta.model_size

    @property
    def times(self) -> np.ndarray:
        """(N,) presentation time of each frame in seconds from the first: the stream's own
        timestamps (variable frame rate honoured), or k / fps for caches and sources without them."""
        if self._times is None:
            path = self.path / TIMES_FILE
            times = np.load(path) if path.exists() else None
            if times is None or len(times) != self.n_frames:
                times = np.arange(self.n_frames) / self.fps
            self._times = times
        return self._times

    def time_of(self, k: int) -> float:
        """Seconds from the first frame to frame ``k``."""
        return float(self.times[self._check_frame(k)])

    @property
    def model_frames(self) -> np.memmap:
        """uint8 (n_frames, S, S, 3) RGB, memory-mapped read-only: slices load on demand."""
        return self._model

    def _check_frame(self, k: int) -> int:
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
            raise FrameIndexError(f"frame index must be an integer, got {k!r}")
        if not 0 <= k < self.n_frames:
            raise FrameIndexError(f"frame {k} is outside the video (0..{self.n_frames - 1})")
        return int(k)

    def display_jpeg(self, k: int) -> bytes:
        """The JPEG bytes of frame ``k`` at display size (a slice of the mapped file)."""
        k = self._check_frame(k)
        return self._display[int(self._offsets[k]) : int(self._offsets[k + 1])]

    def display_frame(self, k: int) -> np.ndarray:
        """Frame ``k`` at display size as RGB uint8 (H, W, 3), decoded from its JPEG."""
        data = np.frombuffer(self.display_jpeg(k), np.uint8)
        return cv2.cvtColor(cv2.imdecode(data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)

    def close(self) -> None:
        """Release the mapped files (the arrays handed out before stay valid until dropped)."""
        self._display.close()

    def __enter__(self) -> FrameCache:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"FrameCache({str(self.path)!r}, n_frames={self.n_frames}, fps={self.fps})"


def _check_fingerprint(fp: str) -> str:
    # It becomes a folder name: refuse anything that could name another path.
    if not isinstance(fp, str) or not _FINGERPRINT_RE.fullmatch(fp):
        raise ValueError(f"fingerprint must be 32 lowercase hex digits, got {fp!r}")
    return fp


def open_cache(cache_root: str | Path, fingerprint: str) -> FrameCache | None:
    """The complete cache for ``fingerprint`` under ``cache_root``, or None if absent or incomplete.

    Incomplete means: no ``meta.json``, an unreadable or other-version one, or files whose sizes
    disagree with it (e.g. truncated by a full disk). Raises ValueError for a malformed
    fingerprint.
    """
    directory = Path(cache_root) / _check_fingerprint(fingerprint)
    try:
        raw = json.loads((directory / META_FILE).read_text())
        if raw.get("version") != CACHE_FORMAT_VERSION:
            return None
        meta = CacheMeta(**raw)
        if meta.fingerprint != fingerprint:
            return None
        offsets = np.load(directory / INDEX_FILE)
        model = np.load(directory / MODEL_FILE, mmap_mode="r")
        display_bytes = (directory / DISPLAY_FILE).stat().st_size
    except (OSError, ValueError, TypeError, KeyError, AttributeError):
        return None
    n, s = meta.n_frames, meta.model_size
    if (
        offsets.shape != (n + 1,)
        or offsets.dtype != np.int64
        or int(offsets[-1]) != meta.display_bytes
        or display_bytes != meta.display_bytes
        or model.shape != (n, s, s, 3)
        or model.dtype != np.uint8
    ):
        return None
    try:
        return FrameCache(directory, meta, offsets, model)
    except (OSError, ValueError):
        return None


def _npy_header(n_frames: int, side: int) -> bytes:
    """A version-1.0 .npy header for uint8 (n_frames, side, side, 3), exactly _NPY_HEADER_BYTES long."""
    text = "{'descr': '|u1', 'fortran_order': False, 'shape': (%d, %d, %d, 3), }" % (n_frames, side, side)
    prefix_len = 10  # magic (6) + version (2) + header length (2)
    text = text.ljust(_NPY_HEADER_BYTES - prefix_len - 1) + "\n"
    if prefix_len + len(text) != _NPY_HEADER_BYTES:
        raise ValueError(f"npy header for {n_frames} frames does not fit in {_NPY_HEADER_BYTES} bytes")
    return b"\x93NUMPY\x01\x00" + len(text).to_bytes(2, "little") + text.encode("latin1")


def _remove_stale_partials(root: Path, fp: str) -> None:
    """Delete partial builds (and replaced caches) of ``fp`` left by processes that no longer run."""
    for leftover in [*root.glob(f".{fp}.partial-*"), *root.glob(f".{fp}.old-*")]:
        try:
            pid = int(leftover.name.rsplit(".", 1)[1].split("-")[1])
        except (IndexError, ValueError):
            continue
        if not pid_alive(pid):
            shutil.rmtree(leftover, ignore_errors=True)


def _fsync_file(path: Path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def _reusable_cache(
    root: Path, fp: str, source: FrameSource, display: Size, model_size: int, jpeg_quality: int
) -> FrameCache | None:
    """The complete cache of ``fp`` if it was built with these sizes, its fps brought up to date."""
    cache = open_cache(root, fp)
    if cache is None:
        return None
    meta = cache.meta
    built_with = (meta.display_width, meta.display_height, meta.model_size, meta.jpeg_quality)
    if built_with != (*display, model_size, jpeg_quality):
        cache.close()
        return None
    if (meta.fps, meta.fps_origin) != (source.fps, source.fps_origin):
        # Same frames, another rate (e.g. an image folder's fps given this time): swap in a new
        # meta.json rather than decoding again.
        cache.close()
        _write_meta(cache.path, replace(meta, fps=source.fps, fps_origin=source.fps_origin))
        cache = open_cache(root, fp)
    return cache


def build_cache(
    source: FrameSource,
    cache_root: str | Path,
    display_size: Size = DEFAULT_DISPLAY_BOX,
    model_size: int = DEFAULT_MODEL_SIZE,
    progress: ProgressCallback | None = None,
    *,
    jpeg_quality: int = DEFAULT_JPEG_QUALITY,
    reuse: bool = True,
    workers: int | None = None,
) -> FrameCache:
    """Decode ``source`` once into ``cache_root/<fingerprint>/`` and open the result.

    ``display_size`` is a box: display frames keep the source's aspect ratio, fit inside it and
    are never upscaled. Model frames are ``model_size`` square (aspect squashed, as the encoder
    wants). With ``reuse``, a complete cache of the same fingerprint and sizes is returned
    without decoding. ``progress(done, estimate)`` is called as frames are done: after every
    frame when decoding sequentially, a few times a second when chunked (see ProgressCallback).
    ``workers`` is how many threads decode chunks side by side (default: the CPUs this process
    may use); 1 decodes sequentially. The cache is the same either way. Raises VideoError for an
    undecodable source or one that changed while it was read, ValueError for bad sizes.
    """
    if not isinstance(model_size, int) or isinstance(model_size, bool) or model_size < 2:
        raise ValueError(f"model_size must be an integer >= 2, got {model_size!r}")
    if workers is not None and (not isinstance(workers, int) or isinstance(workers, bool) or workers < 1):
        raise ValueError(f"workers must be an integer >= 1 or None, got {workers!r}")
    if not 1 <= int(jpeg_quality) <= 100:
        raise ValueError(f"jpeg_quality must be 1..100, got {jpeg_quality!r}")
    display = fit_within((source.width, source.height), display_size)
    root = Path(cache_root)
    root.mkdir(parents=True, exist_ok=True)
    fp = _check_fingerprint(source.fingerprint)
    final = root / fp
    if reuse:
        existing = _reusable_cache(root, fp, source, display, model_size, jpeg_quality)
        if existing is not None:
            if progress is not None:
                progress(existing.n_frames, existing.n_frames)
            return existing

    _remove_stale_partials(root, fp)
    partial = root / f".{fp}.partial-{os.getpid()}-{secrets.token_hex(4)}"
    partial.mkdir()
    try:
        meta = _write_cache_files(
            source, partial, fp, display, model_size, jpeg_quality, progress, usable_cpus() if workers is None else workers
        )
        if fingerprint(source.path) != fp:
            # Changed since open_source (or during the decode): these frames may be of either.
            raise VideoError(f"{source.path}: changed since it was opened; open it again and rebuild the cache")
        _publish(partial, final)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    cache = open_cache(root, fp)
    if cache is None:
        raise VideoError(f"{final}: cache was written but does not read back as complete ({meta.n_frames} frames)")
    return cache


def _publish(partial: Path, final: Path) -> None:
    """Move a finished partial folder into place, replacing an incomplete or outdated one."""
    for _ in range(3):
        try:
            os.rename(partial, final)
            return
        except OSError:
            if not final.exists():
                raise
            # An old, incomplete or differently-sized cache (or a concurrent build that won):
            # move it aside first so the swap never deletes files in place under a reader.
            trash = final.with_name(f".{final.name}.old-{os.getpid()}-{secrets.token_hex(4)}")
            try:
                os.rename(final, trash)
            except FileNotFoundError:
                continue
            shutil.rmtree(trash, ignore_errors=True)
    os.rename(partial, final)


def _write_meta(directory: Path, meta: CacheMeta) -> None:
    """Write ``meta.json`` atomically (temp file, fsync, rename): readers see old or new, never half."""
    tmp = directory / f"{META_FILE}.{os.getpid()}.tmp"
    tmp.write_text(json.dumps(asdict(meta), indent=2) + "\n")
    _fsync_file(tmp)
    os.rename(tmp, directory / META_FILE)


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # macOS, Windows
        return max(1, os.cpu_count() or 1)


def _full_range_planes(planes: I420) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Limited-range (video) I420 planes expanded to JFIF's full range, as new arrays."""
    return (
        cv2.convertScaleAbs(cv2.max(planes.y, 16), alpha=_Y_ALPHA, beta=_Y_BETA),
        cv2.convertScaleAbs(cv2.max(planes.u, 16), alpha=_C_ALPHA, beta=_C_BETA),
        cv2.convertScaleAbs(cv2.max(planes.v, 16), alpha=_C_ALPHA, beta=_C_BETA),
    )


def _encode_jpeg(planes: I420, quality: int) -> bytes:
    """JPEG bytes (4:2:0) of a frame's I420 planes, with libjpeg-turbo via simplejpeg.

    The planes go in as they are, range-expanded (measured on 640x360: 0.7 ms, against 1.0 ms
    for the RGB frame through OpenCV's imencode, which needs the RGB conversion first, a BGR
    copy, and then its own RGB -> YCbCr pass).
    """
    y, u, v = _full_range_planes(planes)
    try:
        return simplejpeg.encode_jpeg_yuv_planes(y, u, v, quality=quality)
    except (ValueError, RuntimeError) as e:
        raise VideoError(f"a {y.shape[1]}x{y.shape[0]} frame could not be JPEG-encoded ({e})") from e


_opencv_lock = threading.Lock()
_opencv_users = 0  # builds running in this process, each needing OpenCV on one thread
_opencv_threads_before = 0


@contextlib.contextmanager
def _opencv_single_threaded():
    """Run the block with OpenCV's own thread pool off (process-wide), then restore it.

    The build already keeps every core busy with its own threads; OpenCV's pool would split
    each small resize and colour conversion again and its threads spin while they wait for the
    cores those threads hold. Measured on the 2-core AMD EPYC (AVX2 only, the 60 s bench file,
    eight alternating pairs): 9.1 against 9.9 s of CPU a build, 2-3 % of its wall time. Builds
    that overlap in one process share the setting; the last one out restores it.
    """
    global _opencv_users, _opencv_threads_before
    with _opencv_lock:
        if _opencv_users == 0:
            _opencv_threads_before = cv2.getNumThreads()
            cv2.setNumThreads(1)
        _opencv_users += 1
    try:
        yield
    finally:
        with _opencv_lock:
            _opencv_users -= 1
            if _opencv_users == 0:
                cv2.setNumThreads(_opencv_threads_before)


def _lower_worker_priority() -> None:
    """Raise the calling thread's niceness by _WORKER_NICE (Linux only, where it is per thread).

    Elsewhere ``setpriority(PRIO_PROCESS, ...)`` would renice the whole process, so nothing
    is done there. Raising niceness needs no privilege; failure only costs speed.
    """
    if sys.platform != "linux":
        return
    tid = threading.get_native_id()
    try:
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + _WORKER_NICE))
    except OSError:
        pass


def _model_from_display(display: Size, model_size: int) -> bool:
    """Whether model frames are made from the display frames rather than from the source.

    True when the display frame covers the model size on both axes (e.g. 640x360 for 224):
    then one small resize of the display frame, on the worker, replaces a second scaling pass
    on the decoding thread. Otherwise (a model side larger than the display frame) the model
    frame comes from the source, as upscaling the display frame would lose detail.
    """
    return model_size <= min(display)


def _model_frame(display: I420, model_size: int) -> np.ndarray:
    """The model frame (S, S, 3) RGB made from a display frame's planes: scaled as planes,
    converted once at the small size."""
    return rgb_from_i420(display, (model_size, model_size))


def iter_model_frames(
    source: FrameSource, display_size: Size = DEFAULT_DISPLAY_BOX, model_size: int = DEFAULT_MODEL_SIZE
):
    """The model frames :func:`build_cache` stores for ``source``, one at a time, without a cache.

    The same sequential decode and the same scaling (through the display frame when it covers
    the model size), so online labelling sees exactly the pixels the offline pipeline embeds.
    """
    for _, model_rgb in iter_display_and_model_frames(source, display_size, model_size):
        yield model_rgb


def iter_display_and_model_frames(
    source: FrameSource, display_size: Size = DEFAULT_DISPLAY_BOX, model_size: int = DEFAULT_MODEL_SIZE
):
    """(display frame, model frame) pairs of ``source``, one per frame, as :func:`build_cache`
    makes them: the display frame as :class:`I420` planes (or RGB where the model frame does not
    come from it), the model frame as (S, S, 3) RGB."""
    display = fit_within((source.width, source.height), display_size)
    if _model_from_display(display, model_size):
        for (planes,) in source.iter_resized([display], formats=["i420"]):
            yield planes, _model_frame(planes, model_size)
    else:
        yield from source.iter_resized([display, (model_size, model_size)])


def _frame_job(
    display: I420, model_rgb: np.ndarray | None, model_size: int, quality: int
) -> tuple[bytes, np.ndarray]:
    """The worker's part of one frame: its JPEG bytes and its model frame (made from the
    display frame when the decoder did not make one)."""
    if model_rgb is None:
        model_rgb = _model_frame(display, model_size)
    return _encode_jpeg(display, quality), np.ascontiguousarray(model_rgb)


def _write_cache_files(
    source: FrameSource,
    directory: Path,
    fp: str,
    display: Size,
    model_size: int,
    jpeg_quality: int,
    progress: ProgressCallback | None,
    workers: int,
) -> CacheMeta:
    started = time.perf_counter()
    quality = int(jpeg_quality)
    # Chunks write model rows in place with os.pwrite, which Windows lacks.
    chunks = plan_decode_chunks(source, _CHUNK_FRAMES) if workers > 1 and hasattr(os, "pwrite") else None
    with _opencv_single_threaded():
        offsets, decode, decode_workers, stats = _write_frames(
            source, chunks, directory, display, model_size, quality, progress, workers
        )
    n = stats.frames
    np.save(directory / INDEX_FILE, np.asarray(offsets, dtype=np.int64))
    _fsync_file(directory / INDEX_FILE)
    times = np.asarray(stats.times[:n], dtype=np.float64)
    if len(times) == n:
        np.save(directory / TIMES_FILE, times)
        _fsync_file(directory / TIMES_FILE)
    meta = CacheMeta(
        version=CACHE_FORMAT_VERSION,
        fingerprint=fp,
        source_name=source.name,
        source_path=str(source.path),
        source_kind=source.kind,
        n_frames=n,
        fps=source.fps,
        fps_origin=source.fps_origin,
        source_width=source.width,
        source_height=source.height,
        display_width=display[0],
        display_height=display[1],
        model_size=model_size,
        jpeg_quality=int(jpeg_quality),
        display_bytes=offsets[-1],
        skipped_packets=stats.skipped_packets,
        build_seconds=round(time.perf_counter() - started, 3),
        decode=decode,
        decode_workers=decode_workers,
    )
    _write_meta(directory, meta)  # last: its presence means complete
    if progress is not None:
        progress(n, n)
    return meta


def _write_frames(
    source: FrameSource,
    chunks: list[DecodeChunk] | None,
    directory: Path,
    display: Size,
    model_size: int,
    quality: int,
    progress: ProgressCallback | None,
    workers: int,
) -> tuple[list[int], str, int, DecodeStats]:
    """Write ``display.bin`` and ``model.npy``, chunked where ``chunks`` were planned, else (or
    when a chunk breaks its plan) sequentially; return the display offsets, how the frames
    were decoded, by how many threads, and the decode's stats."""
    if chunks is not None:
        stats = DecodeStats()
        decode_workers = min(workers, len(chunks))
        try:
            offsets = _write_frames_chunked(
                source, chunks, directory, display, model_size, quality, progress, stats, decode_workers
            )
            return offsets, "chunked", decode_workers, stats
        except ChunkMismatch as e:
            # Not an error (the sequential decode copes with what a chunk cannot, e.g. a rejected
            # packet), but said, so that a slow build can be told from a fast one.
            _log.info("%s: chunked decode gave up (%s); decoding it sequentially", source.path, e)
            # The sequential decode below rewrites every file from the start; parts go now.
            for part in directory.glob(f".{DISPLAY_FILE}.part*"):
                part.unlink()
    stats = DecodeStats()
    offsets = _write_frames_sequential(source, directory, display, model_size, quality, progress, stats)
    return offsets, "sequential", 1, stats


def _sizes_and_formats(display: Size, model_size: int) -> tuple[bool, list[Size], list[str]]:
    """Whether the model frame comes from the display frame, and what the decoder must give."""
    from_display = _model_from_display(display, model_size)
    sizes = [display] if from_display else [display, (model_size, model_size)]
    # Display frames come as the decoder's planes (fit_within keeps display sides even).
    formats = ["i420"] if from_display else ["i420", "rgb"]
    return from_display, sizes, formats


def _write_frames_chunked(
    source: FrameSource,
    chunks: list[DecodeChunk],
    directory: Path,
    display: Size,
    model_size: int,
    quality: int,
    progress: ProgressCallback | None,
    stats: DecodeStats,
    workers: int,
) -> list[int]:
    """Write ``display.bin`` and ``model.npy`` from ``chunks`` decoded by ``workers`` threads;
    fill ``stats`` and return the display offsets. Raises ChunkMismatch (files half-written)
    when a chunk's decode differs from its plan."""
    from_display, sizes, formats = _sizes_and_formats(display, model_size)
    n = sum(c.n_frames for c in chunks)
    frame_bytes = model_size * model_size * 3
    done = [0] * len(chunks)  # frames finished in each chunk, for progress
    stop = threading.Event()  # set when the build fails, so running chunks end early
    offsets = [0]
    first_time: float | None = None  # times count from the first frame's, as sequentially
    unsynced = 0
    syncing: list[Future[None]] = []

    # The tail: once fewer chunks are left than threads, the idle threads encode the frames the
    # last chunks decode, so each of those runs at the pace of its decode alone (on the 60 s
    # bench file, whole GOPs split 1,000 / 800 frames between two threads).
    finished = [0]
    tail = threading.Event()
    idle_helpers = threading.Semaphore(max(1, workers - 1))
    count_lock = threading.Lock()

    def chunk_finished(_: Future) -> None:
        with count_lock:
            finished[0] += 1
            if len(chunks) - finished[0] < workers:
                tail.set()

    def encode_frame(scaled: tuple, row: int) -> bytes:
        """One frame's JPEG, returned, and its model frame, written to its row."""
        jpeg, model_rgb = _frame_job(scaled[0], None if from_display else scaled[1], model_size, quality)
        os.pwrite(model_fd, model_rgb.data, _NPY_HEADER_BYTES + row * frame_bytes)
        return jpeg

    def encode_on_helper(scaled: tuple, row: int) -> bytes:
        try:
            return encode_frame(scaled, row)
        finally:
            idle_helpers.release()

    def decode_chunk(i: int) -> tuple[Path, list[int], list[float]]:
        """One chunk: JPEGs into a part file of its own, model frames into their rows."""
        chunk = chunks[i]
        part = directory / f".{DISPLAY_FILE}.part{i}"
        lengths: list[int] = []
        seconds: list[float] = []
        # This chunk's JPEGs in frame order: bytes, or a helper's Future in the tail.
        queued: deque[bytes | Future[bytes]] = deque()

        def write_ready(keep: int) -> None:
            # Writes the JPEGs that are ready, and waits for more while over ``keep`` queued.
            while queued and (len(queued) > keep or not isinstance(queued[0], Future) or queued[0].done()):
                item = queued.popleft()
                jpeg = item.result() if isinstance(item, Future) else item
                out.write(jpeg)
                lengths.append(len(jpeg))
                done[i] = len(lengths)

        with open(part, "wb") as out:
            try:
                for k, (t, scaled) in enumerate(source.iter_chunk(chunk, sizes, formats)):
                    if stop.is_set():
                        raise ChunkMismatch("stopped: another chunk failed")
                    row = chunk.first_frame + k
                    if tail.is_set() and idle_helpers.acquire(blocking=False):
                        queued.append(helpers.submit(encode_on_helper, scaled, row))
                    else:
                        queued.append(encode_frame(scaled, row))
                    seconds.append(t)
                    write_ready(_WORKER_QUEUE)
                write_ready(0)
            finally:
                outstanding = [item for item in queued if isinstance(item, Future)]
                for future in outstanding:
                    future.cancel()
                wait(outstanding)  # no row is written after the chunk has ended
        return part, lengths, seconds

    def sync_both() -> None:
        for fd in (display_out.fileno(), model_fd):
            _datasync(fd)

    with (
        open(directory / DISPLAY_FILE, "wb", buffering=0) as display_out,
        open(directory / MODEL_FILE, "wb") as model_out,
        ThreadPoolExecutor(max_workers=1, thread_name_prefix="cache-sync") as flusher,
        ThreadPoolExecutor(max_workers=max(1, workers - 1), thread_name_prefix="cache-help") as helpers,
        ThreadPoolExecutor(max_workers=workers, thread_name_prefix="cache-chunk") as pool,
    ):
        model_out.write(_npy_header(n, model_size))
        model_out.truncate(_NPY_HEADER_BYTES + n * frame_bytes)  # rows are written in place
        model_out.flush()
        model_fd = model_out.fileno()
        # At most two chunks a thread are in flight: parts on disk stay few, and the oldest is
        # appended as soon as it is done, so display.bin grows in frame order.
        pending: deque[Future[tuple[Path, list[int], list[float]]]] = deque()
        submitted = 0
        try:
            while submitted < len(chunks) or pending:
                while submitted < len(chunks) and len(pending) < 2 * workers:
                    pending.append(pool.submit(decode_chunk, submitted))
                    pending[-1].add_done_callback(chunk_finished)
                    submitted += 1
                while not wait([pending[0]], timeout=_CHUNK_PROGRESS_SECONDS).done:
                    if progress is not None:
                        progress(sum(done), n)
                part, lengths, seconds = pending.popleft().result()  # re-raises the chunk's error
                with open(part, "rb") as src:
                    shutil.copyfileobj(src, display_out, 1 << 20)
                part.unlink()
                for length in lengths:
                    offsets.append(offsets[-1] + length)
                if first_time is None:
                    first_time = seconds[0]
                stats.times.extend(t - first_time for t in seconds)
                stats.frames += len(lengths)
                unsynced += sum(lengths) + len(lengths) * frame_bytes
                if unsynced >= _WRITEBACK_BYTES and (not syncing or syncing[-1].done()):
                    syncing.append(flusher.submit(sync_both))
                    unsynced = 0
                if progress is not None:
                    progress(sum(done), n)
            for synced in syncing:
                synced.result()  # a failed write-behind (e.g. a full disk) fails the build here
        except BaseException:
            stop.set()
            for future in pending:
                future.cancel()
            raise
        for fd in (display_out.fileno(), model_fd):
            os.fsync(fd)
    return offsets


def _write_frames_sequential(
    source: FrameSource,
    directory: Path,
    display: Size,
    model_size: int,
    quality: int,
    progress: ProgressCallback | None,
    stats: DecodeStats,
) -> list[int]:
    """Write ``display.bin`` and ``model.npy`` from one sequential decode; fill ``stats`` and
    return the display offsets."""
    total_hint = source.frame_count_hint
    offsets = [0]
    display_path, model_path = directory / DISPLAY_FILE, directory / MODEL_FILE
    from_display, sizes, formats = _sizes_and_formats(display, model_size)
    # This thread only decodes and scales to display size; it is the pace-setting chain with the
    # decoder's frame threads, so it does nothing else. A worker thread (OpenCV and simplejpeg
    # release the GIL), at a lower priority, makes the model frame and the JPEG and writes both.
    # One worker runs the jobs in submission order, so the files grow in frame order; this
    # thread waits on the oldest job only to stay at most _WORKER_QUEUE frames ahead of it.
    pending: deque[Future[None]] = deque()
    unsynced = [0]  # bytes written since the last write-behind sync was started
    syncing: list[Future[None]] = []

    def sync_both() -> None:
        for f in (display_out, model_out):
            _datasync(f.fileno())

    def encode_and_write(display_frame: I420, model_rgb: np.ndarray | None) -> None:
        jpeg, model_rgb = _frame_job(display_frame, model_rgb, model_size, quality)
        display_out.write(jpeg)
        offsets.append(offsets[-1] + len(jpeg))
        model_out.write(model_rgb.data)
        unsynced[0] += len(jpeg) + model_rgb.nbytes
        if unsynced[0] >= _WRITEBACK_BYTES and (not syncing or syncing[-1].done()):  # one sync at a time
            display_out.flush()
            model_out.flush()
            syncing.append(flusher.submit(sync_both))
            unsynced[0] = 0

    with (
        open(display_path, "wb") as display_out,
        open(model_path, "wb") as model_out,
        ThreadPoolExecutor(max_workers=1, thread_name_prefix="cache-sync") as flusher,
        ThreadPoolExecutor(max_workers=1, thread_name_prefix="cache", initializer=_lower_worker_priority) as worker,
    ):
        model_out.write(_npy_header(0, model_size))
        for scaled in source.iter_resized(sizes, stats, formats):
            model_rgb = None if from_display else scaled[1]
            pending.append(worker.submit(encode_and_write, scaled[0], model_rgb))
            if len(pending) > _WORKER_QUEUE:
                pending.popleft().result()  # re-raises the worker's error, if any
            if progress is not None:
                progress(stats.frames, max(total_hint, stats.frames) if total_hint else None)
        while pending:
            pending.popleft().result()
        for done in syncing:
            done.result()  # a failed write-behind (e.g. a full disk) fails the build here
        model_out.seek(0)
        model_out.write(_npy_header(stats.frames, model_size))
        for f in (display_out, model_out):
            f.flush()
            os.fsync(f.fileno())
    return offsets


class TqdmProgress:
    """A ProgressCallback that drives a tqdm bar; the container's estimate is only a hint.

    Use as ``with TqdmProgress("caching drive.mp4") as bar: build_cache(src, root, progress=bar)``.
    """

    def __init__(self, description: str, **tqdm_kwargs):
        from tqdm import tqdm  # imported here: only the CLI needs it

        self._bar = tqdm(total=None, desc=description, unit="frame", **tqdm_kwargs)

    def __call__(self, done: int, total: int | None) -> None:
        if total is not None and total != self._bar.total:
            self._bar.total = total
        self._bar.update(done - self._bar.n)

    def close(self) -> None:
        """Finish the bar."""
        self._bar.close()

    def __enter__(self) -> TqdmProgress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
