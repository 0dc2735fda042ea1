"""Frame sources: video files and folders of images, read strictly sequentially.

Frame k of a source is the k-th frame of a sequential decode from the start. Nothing trusts a
container's frame count or lands on a frame by seeking: long-GOP H.264 makes codec seeking slow,
and container counts and seek targets disagree with a sequential decode often enough (edit lists,
variable frame rate, broken indexes) that the only count worth keeping is the one a decode
learns. ``annotator.media.framecache`` runs that decode and keeps what it saw.

The one exception is checked, not trusted: :func:`plan_decode_chunks` cuts an MP4/MOV or
Matroska file at keyframes, from the demuxer's packet timestamps alone, so that several
single-threaded decoders can each start at a keyframe and run to the next cut
(:meth:`FrameSource.iter_chunk`). Each chunk must yield exactly the timestamps its plan gives,
in order, or it raises :class:`ChunkMismatch` and the caller decodes sequentially. A decoder
that starts at a keyframe produces the same frames from there as one that ran from the start
(that is what a keyframe, an MP4 sync sample, is); the tests check the cache byte for byte
against the sequential one.

Video files are decoded with PyAV (FFmpeg). Scaled frames are made from the decoder's YUV
planes with OpenCV (area-style downscaling, then one colour conversion at the small size):
converting the full frame to RGB and resizing with ``INTER_AREA`` afterwards is the bottleneck
otherwise (see shared/notes/performance.md).
"""

from __future__ import annotations

import hashlib
import math
import os
import re
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Literal, NamedTuple, Sequence

import av
import av.error
import cv2
import numpy as np
from av.video.reformatter import Interpolation, VideoReformatter

from ..core.errors import ScenemarkError, UserError

Size = tuple[int, int]
"""(width, height) in pixels."""

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png")
"""File types an image folder may hold (case-insensitive); other files are ignored."""

VIDEO_EXTENSIONS = (".mp4", ".mov", ".m4v", ".avi", ".mkv", ".webm", ".mpg", ".mpeg", ".ts", ".mts")
"""File types taken for videos when a folder of drives is listed (``scenemark label``); any file
PyAV reads can still be named directly."""

DEFAULT_FPS = 10.0
"""Frame rate given to image folders (and the rare video without one) when ``fps`` is not passed.

Image folders carry no frame rate; 10 fps is a middle value between dashcam frame dumps (30) and
key-frame datasets such as nuScenes (2). ``FrameSource.fps_origin`` says ``"default"`` so a UI
can ask the user to confirm it.
"""

FINGERPRINT_WINDOW = 1 << 20  # bytes hashed at the start, middle and end of a video file
FOLDER_SAMPLE_FILES = 16  # image files whose bytes are sampled for a folder's fingerprint
FOLDER_SAMPLE_BYTES = 64 << 10  # bytes hashed at the start and end of each sampled image
_FINGERPRINT_VERSION = b"scenemark-fingerprint-v1"

# Colour spaces for which OpenCV's BT.601 limited-range I420 conversion is the right one
# (FFmpeg treats "unspecified" as BT.601 too); anything else goes through swscale.
_BT601_COLORSPACES = {2, 5, 6}  # AVCOL_SPC_UNSPECIFIED, BT470BG, SMPTE170M
_JPEG_COLOR_RANGE = 2  # AVCOL_RANGE_JPEG: full-range YUV


class I420(NamedTuple):
    """A frame as BT.601 limited-range 4:2:0 planes: ``y`` (H, W), ``u`` and ``v`` (H/2, W/2), uint8.

    What ``FrameSource.iter_resized`` yields for a size asked for as ``"i420"``: the decoder's own
    planes scaled, before any colour conversion, so a consumer that wants YUV (a JPEG encoder)
    skips the round trip through RGB. :func:`rgb_from_i420` turns it into RGB at any size.
    """

    y: np.ndarray
    u: np.ndarray
    v: np.ndarray


FrameFormat = Literal["rgb", "i420"]
"""How ``iter_resized`` delivers one size: an RGB (H, W, 3) array or an :class:`I420`."""


class VideoError(UserError):
    """A path that cannot be used as a frame source; the message names it and what was expected."""


@dataclass
class DecodeStats:
    """Filled in while a source is decoded: frames delivered and packets the decoder rejected."""

    frames: int = 0
    skipped_packets: int = 0
    # Presentation time of each delivered frame in seconds from the first (video files: the
    # stream's timestamps, so variable frame rate is honoured; image folders: k / fps).
    times: list[float] = field(default_factory=list)


@dataclass(frozen=True)
class DecodeChunk:
    """Consecutive frames of a video that a decoder can produce on its own: ``first_frame`` is
    their index in the sequential decode, ``pts`` their presentation timestamps in the stream's
    time base, in order; ``pts[0]`` is a keyframe's. ``next_pts`` is the first timestamp of the
    next chunk, or None for the last chunk (it runs to the end of the video)."""

    first_frame: int
    pts: tuple[int, ...]
    next_pts: int | None = None

    @property
    def n_frames(self) -> int:
        return len(self.pts)


class ChunkMismatch(ScenemarkError):
    """A chunk's decode did not give exactly the frames its plan expects (a skipped packet, a
    frame the decoder dropped or reordered, an inexact seek): decode the video sequentially."""


# Containers whose demuxer seeks to a keyframe by its timestamp from an index, so a chunk can
# start where it was cut; others (MPEG-TS, AVI, ...) are decoded sequentially.
_CHUNKABLE_FORMATS = frozenset({"mov", "mp4", "m4a", "3gp", "3g2", "mj2", "matroska", "webm"})


def chunks_from_timestamps(packet_pts: Sequence[int], keyframe_pts: Sequence[int], frames_per_chunk: int) -> list[DecodeChunk] | None:
    """Cut a video's frames, in presentation order, into chunks of about ``frames_per_chunk``
    frames that each start at a keyframe (pure: timestamps in, plan out).

    ``packet_pts`` are the presentation timestamps of all the video's frames in any order,
    ``keyframe_pts`` those of its keyframes. Each cut is the first keyframe at or after the
    previous cut plus ``frames_per_chunk``. None where no plan can be trusted or none helps:
    duplicate timestamps, a first frame that is not a keyframe, or a single chunk.
    """
    order = sorted(packet_pts)
    keys = set(keyframe_pts)
    if not order or len(set(order)) != len(order) or order[0] not in keys or frames_per_chunk < 1:
        return None
    starts = [i for i, p in enumerate(order) if p in keys]
    bounds = [0]
    for s in starts[1:]:
        if s - bounds[-1] >= frames_per_chunk:
            bounds.append(s)
    if len(bounds) < 2:
        return None
    bounds.append(len(order))
    return [
        DecodeChunk(a, tuple(order[a:b]), order[b] if b < len(order) else None) for a, b in zip(bounds, bounds[1:])
    ]


def _expected_input() -> str:
    return (
        "expected a video file (mp4, avi, mov, mkv, ...) or a folder of images ("
        + ", ".join(e.lstrip(".") for e in IMAGE_EXTENSIONS)
        + ")"
    )


def fit_within(size: Size, box: Size) -> Size:
    """The largest even (width, height) with ``size``'s aspect ratio that fits in ``box``.

    Never upscales (a small video keeps its size, rounded down to even); even sides because
    4:2:0 frames are converted at that size.
    """
    width, height = size
    box_w, box_h = box
    if width <= 0 or height <= 0:
        raise ValueError(f"frame size must be positive, got {width}x{height}")
    if box_w < 2 or box_h < 2:
        raise ValueError(f"size box must be at least 2x2, got {box_w}x{box_h}")
    scale = min(box_w / width, box_h / height, 1.0)
    return max(2, int(width * scale) // 2 * 2), max(2, int(height * scale) // 2 * 2)


def _check_sizes(sizes: Sequence[Size]) -> list[Size]:
    out = []
    for size in sizes:
        w, h = (int(v) for v in size)
        if w < 1 or h < 1:
            raise ValueError(f"output size must be positive, got {size!r}")
        out.append((w, h))
    return out


def downscale(image: np.ndarray, size: Size) -> np.ndarray:
    """Resize ``image`` to ``size`` (width, height), antialiased when shrinking, cheaply.

    OpenCV's ``INTER_AREA`` is fast only when both axes shrink by integer factors (by 2 and 2
    it costs ~1/40 of a non-integer shrink). So a shrink by r > 2 goes linearly to
    f = ceil(r / 2) times the target (a linear step of at most 2x on each axis, which aliases
    little) and is then area-averaged by the integer f. Shrinks by at most 2x, and
    enlargements, are linear.
    """
    w, h = size
    src_h, src_w = image.shape[:2]
    if (src_w, src_h) == (w, h):
        return image
    if src_w % w == 0 and src_h % h == 0:
        return cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
    factor = math.ceil(max(src_w / w, src_h / h) / 2)
    if factor <= 1:
        return cv2.resize(image, (w, h), interpolation=cv2.INTER_LINEAR)
    step = cv2.resize(image, (w * factor, h * factor), interpolation=cv2.INTER_LINEAR)
    return cv2.resize(step, (w, h), interpolation=cv2.INTER_AREA)


def _check_formats(formats: Sequence[str] | None, sizes: Sequence[Size]) -> list[str]:
    formats = ["rgb"] * len(sizes) if formats is None else list(formats)
    if len(formats) != len(sizes):
        raise ValueError(f"one format per size expected, got {len(formats)} formats for {len(sizes)} sizes")
    for f, (w, h) in zip(formats, sizes):
        if f not in ("rgb", "i420"):
            raise ValueError(f"frame format must be 'rgb' or 'i420', got {f!r}")
        if f == "i420" and (w % 2 or h % 2):
            raise ValueError(f"an i420 frame needs an even width and height (4:2:0), got {w}x{h}")
    return formats


def _plane_view(plane) -> np.ndarray:
    """A zero-copy (height, width) view of one 8-bit plane of a decoded frame."""
    rows = np.frombuffer(plane, np.uint8).reshape(plane.height, plane.line_size)
    return rows[:, : plane.width]


def _i420_to_rgb(y: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    h, w = y.shape
    packed = np.concatenate([y.ravel(), u.ravel(), v.ravel()]).reshape(h * 3 // 2, w)
    return cv2.cvtColor(packed, cv2.COLOR_YUV2RGB_I420)


def _scale_i420(planes: I420, size: Size) -> I420:
    """``planes`` scaled to ``size``, which must be even."""
    w, h = size
    y, u, v = planes
    return I420(downscale(y, (w, h)), downscale(u, (w // 2, h // 2)), downscale(v, (w // 2, h // 2)))


def i420_from_rgb(rgb: np.ndarray) -> I420:
    """RGB (H, W, 3) uint8 with even sides as BT.601 limited-range I420 (OpenCV's conversion,
    the inverse of the one :func:`rgb_from_i420` uses)."""
    h, w = rgb.shape[:2]
    packed = cv2.cvtColor(rgb, cv2.COLOR_RGB2YUV_I420)
    chroma = packed[h:].reshape(2, h // 2, w // 2)  # U rows, then V rows, each w/2 wide
    return I420(packed[:h], chroma[0], chroma[1])


def rgb_from_i420(planes: I420, size: Size) -> np.ndarray:
    """The frame ``planes`` hold, as RGB uint8 (H, W, 3) at ``size`` (width, height).

    Planes are scaled first and converted once at the small size (cheaper than the other way
    round); an odd side is converted one pixel larger and cropped, as 4:2:0 needs even sides.
    """
    w, h = size
    ew, eh = w + w % 2, h + h % 2
    if planes.y.shape != (eh, ew):
        planes = _scale_i420(planes, (ew, eh))
    rgb = _i420_to_rgb(*planes)
    return rgb if (ew, eh) == (w, h) else np.ascontiguousarray(rgb[:h, :w])


def _rotate(item: np.ndarray | I420, turns: int) -> np.ndarray | I420:
    if isinstance(item, I420):
        return I420(*(np.ascontiguousarray(np.rot90(p, turns)) for p in item))
    return np.ascontiguousarray(np.rot90(item, turns))


class _FrameScaler:
    """Turns decoded video frames into RGB arrays or I420 planes at the requested sizes.

    Fast path (4:2:0, BT.601 or unspecified colour space, limited range, even frame size):
    scale the Y, U, V planes with ``downscale`` -- largest output first, each from the previous
    output's planes when those still cover it, which is cheaper than from the full frame -- and,
    for RGB outputs, convert colour once at the small size. Other frames go through swscale
    (PyAV ``reformat``) to RGB, which honours their colour space and range; their I420 outputs
    are converted from that RGB.
    """

    def __init__(self, sizes: Sequence[Size], formats: Sequence[str]):
        self.sizes = list(sizes)
        self.formats = list(formats)
        self._reformatters = [VideoReformatter() for _ in self.sizes]
        self._order = sorted(range(len(self.sizes)), key=lambda i: -self.sizes[i][0] * self.sizes[i][1])

    @staticmethod
    def _fast_path_ok(frame: av.VideoFrame) -> bool:
        return (
            frame.format.name == "yuv420p"
            and frame.width % 2 == 0
            and frame.height % 2 == 0
            and frame.colorspace in _BT601_COLORSPACES
            and frame.color_range != _JPEG_COLOR_RANGE
        )

    def __call__(self, frame: av.VideoFrame) -> tuple[np.ndarray | I420, ...]:
        return self._fast(frame) if self._fast_path_ok(frame) else self._swscale(frame)

    def _fast(self, frame: av.VideoFrame) -> tuple[np.ndarray | I420, ...]:
        out: list[np.ndarray | I420] = [np.empty(0, np.uint8)] * len(self.sizes)
        full = I420(*(_plane_view(p) for p in frame.planes))
        planes = full
        for i in self._order:
            w, h = self.sizes[i]
            # Odd sides cannot be 4:2:0: scale one pixel larger (rgb_from_i420 crops it off).
            ew, eh = w + w % 2, h + h % 2
            if planes.y.shape[1] < ew or planes.y.shape[0] < eh:
                planes = full  # the previous output is smaller on one axis: start again from the frame
            planes = _scale_i420(planes, (ew, eh))
            out[i] = planes if self.formats[i] == "i420" else rgb_from_i420(planes, (w, h))
        return tuple(out)

    def _swscale(self, frame: av.VideoFrame) -> tuple[np.ndarray | I420, ...]:
        out = []
        for reformatter, (w, h), fmt in zip(self._reformatters, self.sizes, self.formats):
            rgb = reformatter.reformat(
                frame,
                w,
                h,
                "rgb24",
                interpolation=Interpolation.AREA,
                src_color_range=frame.color_range,
                dst_color_range=_JPEG_COLOR_RANGE,
            ).to_ndarray()
            out.append(i420_from_rgb(rgb) if fmt == "i420" else rgb)
        return tuple(out)


@dataclass(frozen=True)
class FrameSource:
    """A video file or image folder that yields RGB uint8 frames (H, W, 3) sequentially.

    ``fps_origin`` says where ``fps`` came from: ``"container"`` (the video's own rate),
    ``"given"`` (the caller's ``fps``) or ``"default"`` (``DEFAULT_FPS``).
    ``frame_count_hint`` is the container's estimate for videos (or None; never trust it: the
    true count is learned by decoding) and the exact number of files for folders.
    ``fingerprint`` is ``fingerprint(path)`` when the source was opened.
    """

    path: Path
    name: str
    kind: Literal["video", "images"]
    fps: float
    fps_origin: Literal["container", "given", "default"]
    width: int
    height: int
    frame_count_hint: int | None
    fingerprint: str
    image_files: tuple[Path, ...] = field(default=(), repr=False)
    rotation: int = 0  # degrees counter-clockwise a player turns the decoded frames (display matrix)

    def __iter__(self) -> Iterator[np.ndarray]:
        """Full-size RGB frames, in order."""
        for (frame,) in self.iter_resized([(self.width, self.height)]):
            yield frame

    def iter_resized(
        self, sizes: Sequence[Size], stats: DecodeStats | None = None, formats: Sequence[FrameFormat] | None = None
    ) -> Iterator[tuple[np.ndarray | I420, ...]]:
        """One tuple per frame, in order: the frame at each (width, height) in ``sizes``.

        Each size comes as RGB uint8 (H, W, 3), or as :class:`I420` planes where ``formats``
        (one per size, default all ``"rgb"``) says ``"i420"`` (even sizes only). A single
        sequential decode serves every size (no seeking). Packets the decoder rejects are
        skipped and counted in ``stats``, as FFmpeg and OpenCV skip them; a decode that yields
        no frame at all raises VideoError.
        """
        sizes = _check_sizes(sizes)
        formats = _check_formats(formats, sizes)
        stats = stats if stats is not None else DecodeStats()
        if self.kind == "images":
            frames = self._iter_images(sizes, formats, stats)
        else:
            frames = self._iter_video(sizes, formats, stats)
        for item in frames:
            stats.frames += 1
            yield item
        if stats.frames == 0:
            raise VideoError(f"{self.path}: no decodable frames; {_expected_input()}")

    def iter_chunk(
        self, chunk: DecodeChunk, sizes: Sequence[Size], formats: Sequence[FrameFormat] | None = None
    ) -> Iterator[tuple[float, tuple[np.ndarray | I420, ...]]]:
        """The frames of ``chunk`` (from :func:`plan_decode_chunks`), each as ``(seconds, scaled)``:
        its presentation time in stream seconds (not yet counted from the video's first frame)
        and what :meth:`iter_resized` gives for it.

        Decodes on the calling thread alone, from the chunk's keyframe, so several chunks can
        run side by side. Raises :class:`ChunkMismatch` unless the frames' timestamps are
        exactly ``chunk.pts``, in order, with no packet skipped.
        """
        sizes = _check_sizes(sizes)
        formats = _check_formats(formats, sizes)
        turns, scaler = self._scaler(sizes, formats)
        first, expected = chunk.pts[0], chunk.pts
        with self._open_container() as container:
            stream = container.streams.video[0]
            stream.thread_count = 1  # the chunks are the parallelism; frame threads would cost CPU
            done = 0
            try:
                container.seek(first, stream=stream, backward=True, any_frame=False)
                packets = container.demux(stream)
                while True:
                    packet = next(packets, None)
                    if packet is not None and not packet.size:
                        continue  # the demuxer's end-of-stream marker; flushed below, once
                    for frame in stream.decode(packet):
                        if frame.pts is not None and frame.pts < first:
                            continue  # an open GOP's leading frames: the previous chunk has them
                        if done == len(expected):
                            if frame.pts != chunk.next_pts:  # also: frames after what was planned as the end
                                raise ChunkMismatch(f"frame pts {frame.pts} after the chunk's last, not {chunk.next_pts}")
                            return
                        if frame.pts != expected[done]:
                            raise ChunkMismatch(f"frame {chunk.first_frame + done}: pts {frame.pts}, expected {expected[done]}")
                        scaled = scaler(frame)
                        done += 1
                        yield float(frame.time), tuple(_rotate(f, turns) for f in scaled) if turns else scaled
                    if packet is None:
                        break
            except av.error.FFmpegError as e:  # a rejected packet or a demuxer error: the sequential decode copes
                raise ChunkMismatch(f"decoding from pts {first}: {e}") from e
            if done != len(expected):
                raise ChunkMismatch(f"{done} frames from pts {first}, expected {len(expected)}")

    def _open_container(self):
        """The video file opened with PyAV; VideoError naming it when FFmpeg cannot read it."""
        try:
            return av.open(str(self.path))
        except (av.error.FFmpegError, OSError) as e:
            raise VideoError(f"{self.path}: cannot be opened as a video ({e}); {_expected_input()}") from e

    def _scaler(self, sizes: list[Size], formats: list[str]) -> tuple[int, _FrameScaler]:
        # A rotated stream (phones record portrait as landscape plus a display matrix) is scaled in
        # its stored orientation, then turned as a player shows it: width and height swap at 90/270.
        turns = (self.rotation // 90) % 4
        return turns, _FrameScaler([(h, w) for w, h in sizes] if turns % 2 else sizes, formats)

    def _iter_video(self, sizes: list[Size], formats: list[str], stats: DecodeStats) -> Iterator[tuple[np.ndarray | I420, ...]]:
        turns, scaler = self._scaler(sizes, formats)
        with self._open_container() as container:
            if not container.streams.video:
                raise VideoError(f"{self.path}: holds no video stream any more; {_expected_input()}")
            stream = container.streams.video[0]
            # Frame threads decode ahead while this thread scales and stores: output order and
            # content are unchanged.
            stream.thread_type = "AUTO"
            flushed = False
            first_time: float | None = None
            packets = container.demux(stream)
            while not flushed:
                try:
                    packet = next(packets, None)
                except av.error.FFmpegError:
                    # A demuxer error mid-file (e.g. a truncated download): what decoded so far stands.
                    stats.skipped_packets += 1
                    packet = None
                if packet is not None and not packet.size:
                    continue  # the demuxer's end-of-stream marker; flushed below, once
                flushed = packet is None
                try:
                    decoded = stream.decode(None if flushed else packet)
                except av.error.InvalidDataError:
                    stats.skipped_packets += 1
                    continue
                for frame in decoded:
                    t = frame.time
                    if t is None or not math.isfinite(t):  # no timestamp: continue the clock
                        stats.times.append(stats.times[-1] + 1.0 / self.fps if stats.times else 0.0)
                    else:
                        first_time = t if first_time is None else first_time
                        stats.times.append(t - first_time)
                    scaled = scaler(frame)
                    yield tuple(_rotate(f, turns) for f in scaled) if turns else scaled

    def _iter_images(self, sizes: list[Size], formats: list[str], stats: DecodeStats) -> Iterator[tuple[np.ndarray | I420, ...]]:
        for index, path in enumerate(self.image_files):
            rgb = _read_image(path)
            if rgb.shape[:2] != (self.height, self.width):
                raise VideoError(
                    f"{path}: image {index} is {rgb.shape[1]}x{rgb.shape[0]}, expected "
                    f"{self.width}x{self.height} like the folder's first image"
                )
            stats.times.append(index / self.fps)
            scaled = (downscale(rgb, size) for size in sizes)
            yield tuple(i420_from_rgb(f) if fmt == "i420" else f for f, fmt in zip(scaled, formats))


def plan_decode_chunks(source: FrameSource, frames_per_chunk: int) -> list[DecodeChunk] | None:
    """``source``'s frames cut at keyframes into chunks of about ``frames_per_chunk``, from the
    demuxer's packets alone (no decoding), or None where chunks cannot be planned: an image
    folder, a container not known to seek by index (see ``_CHUNKABLE_FORMATS``), a packet
    without a timestamp, a corrupt or discarded packet (an edit list's), or too few keyframes."""
    if source.kind != "video":
        return None
    try:
        with av.open(str(source.path)) as container:
            if not set(container.format.name.split(",")) & _CHUNKABLE_FORMATS or not container.streams.video:
                return None
            stream = container.streams.video[0]
            pts: list[int] = []
            keys: list[int] = []
            for packet in container.demux(stream):
                if not packet.size:
                    continue
                if packet.pts is None or packet.is_corrupt or packet.is_discard:
                    return None
                pts.append(packet.pts)
                if packet.is_keyframe:
                    keys.append(packet.pts)
    except (av.error.FFmpegError, OSError):
        return None
    return chunks_from_timestamps(pts, keys, frames_per_chunk)


def _read_image(path: Path) -> np.ndarray:
    try:
        data = np.fromfile(path, np.uint8)
    except OSError as e:
        raise VideoError(f"{path}: image cannot be read ({e.strerror or e}); expected a JPEG or PNG file") from e
    bgr = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if bgr is None:
        raise VideoError(f"{path}: not a readable image; expected a JPEG or PNG file")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _natural_key(name: str) -> tuple[list, str]:
    # "frame2.jpg" before "frame10.jpg"; zero-padded names sort as plain text would. Split parts
    # alternate text, number, text, ... so the comparisons are always like with like; the name
    # itself breaks ties ("a1" / "A1", "01" / "1") so the order never depends on the listing.
    parts = re.split(r"(\d+)", name)
    return [int(p) if i % 2 else p.lower() for i, p in enumerate(parts)], name


def list_images(folder: Path) -> list[Path]:
    """Image files directly in ``folder`` (not hidden), sorted by name with digit runs as numbers."""
    try:
        with os.scandir(folder) as entries:
            names = [e.name for e in entries if e.is_file() and not e.name.startswith(".")]
    except OSError as e:
        raise VideoError(f"{folder}: folder cannot be read ({e.strerror}); {_expected_input()}") from e
    images = [n for n in names if n.lower().endswith(IMAGE_EXTENSIONS)]
    return [folder / n for n in sorted(images, key=_natural_key)]


def _check_fps(fps: float | None, path: Path) -> float | None:
    if fps is None:
        return None
    try:
        value = float(fps)
    except (TypeError, ValueError):
        value = math.nan
    if not math.isfinite(value) or value <= 0:
        raise VideoError(f"{path}: fps must be a positive number, got {fps!r}")
    return value


def _check_readable_file(path: Path, st: os.stat_result) -> None:
    if not stat.S_ISREG(st.st_mode):
        raise VideoError(f"{path}: not a regular file or folder; {_expected_input()}")
    if st.st_size == 0:
        raise VideoError(f"{path}: file is empty (0 bytes); {_expected_input()}")
    try:
        with open(path, "rb") as f:
            f.read(1)
    except OSError as e:
        raise VideoError(f"{path}: file cannot be read ({e.strerror}); {_expected_input()}") from e


def open_source(path: str | Path, fps: float | None = None) -> FrameSource:
    """Open a video file or a folder of images as a FrameSource, checking it yields a frame.

    ``fps``: frames per second; overrides a video's own rate, and is the rate of an image
    folder (``DEFAULT_FPS`` when not given). Folders: files ending .jpg/.jpeg/.png directly in
    the folder, hidden files skipped, sorted by name (digit runs compared as numbers), all the
    size of the first. Opening decodes the first frame (to be sure there is one and to learn
    its true size) but never counts frames.
    Raises VideoError: missing path, unreadable, empty file, not a video (e.g. text renamed
    .mp4), no video stream, folder with no images, no decodable frame.
    """
    path = Path(path)
    given_fps = _check_fps(fps, path)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise VideoError(f"{path}: no such file or folder; {_expected_input()}") from None
    except OSError as e:
        raise VideoError(f"{path}: cannot be accessed ({e.strerror}); {_expected_input()}") from e
    if stat.S_ISDIR(st.st_mode):
        return _open_folder(path, given_fps)
    _check_readable_file(path, st)
    if path.suffix.lower() in IMAGE_EXTENSIONS:
        raise VideoError(f"{path}: a single image; pass the folder that holds the frames ({_expected_input()})")
    return _open_video(path, given_fps)


def _open_folder(folder: Path, given_fps: float | None) -> FrameSource:
    images = list_images(folder)
    if not images:
        raise VideoError(f"{folder}: folder holds no images; {_expected_input()}")
    first = _read_image(images[0])
    return FrameSource(
        path=folder,
        name=folder.name,
        kind="images",
        fps=given_fps if given_fps is not None else DEFAULT_FPS,
        fps_origin="given" if given_fps is not None else "default",
        width=int(first.shape[1]),
        height=int(first.shape[0]),
        frame_count_hint=len(images),
        fingerprint=fingerprint(folder),
        image_files=tuple(images),
    )


def _open_video(path: Path, given_fps: float | None) -> FrameSource:
    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, OSError, UnicodeDecodeError) as e:
        reason = getattr(e, "strerror", None) or str(e)
        raise VideoError(f"{path}: not a video FFmpeg can read ({reason}); {_expected_input()}") from e
    with container:
        if not container.streams.video:
            raise VideoError(f"{path}: holds no video stream; {_expected_input()}")
        stream = container.streams.video[0]
        rate = stream.average_rate or stream.guessed_rate
        hint = _frame_count_hint(container, stream, float(rate) if rate else None)
    # The size the decoder really produces (a stream header can disagree), from the first frame;
    # this also proves there is a decodable frame.
    width, height, rotation = _first_frame_geometry(path)
    if rotation % 180:
        width, height = height, width
    if given_fps is not None:
        fps, origin = given_fps, "given"
    elif rate and float(rate) > 0:
        fps, origin = float(rate), "container"
    else:
        fps, origin = DEFAULT_FPS, "default"
    return FrameSource(
        path, path.name, "video", fps, origin, width, height, hint, fingerprint(path), rotation=rotation  # type: ignore[arg-type]
    )


def _first_frame_geometry(path: Path) -> tuple[int, int, int]:
    """(width, height, rotation) of the first decodable frame: stored size, display rotation in
    degrees counter-clockwise rounded to a quarter turn (0, 90, 180 or 270)."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        for packet in container.demux(stream):
            try:
                for frame in stream.decode(packet) if packet.size else stream.decode(None):
                    rotation = int(round(float(getattr(frame, "rotation", 0) or 0) / 90.0)) * 90 % 360
                    return frame.width, frame.height, rotation
            except av.error.InvalidDataError:
                continue
    raise VideoError(f"{path}: no decodable frames; {_expected_input()}")


def _frame_count_hint(container, stream, fps: float | None) -> int | None:
    """The container's idea of the frame count: the stream's sample count, else duration x fps."""
    if stream.frames:
        return int(stream.frames)
    seconds = None
    if stream.duration and stream.time_base:
        seconds = float(stream.duration * stream.time_base)
    elif container.duration:
        seconds = container.duration / av.time_base
    if seconds and fps:
        return max(1, round(seconds * fps))
    return None


def fingerprint(path: str | Path) -> str:
    """A 32-hex-digit identity of a video file or image folder, independent of name and mtime.

    File: BLAKE2b over the size and the first, middle and last 1 MiB (the whole file when
    smaller than 3 MiB). Re-encodes, truncation and appended data change it; copying or renaming
    the file does not (so a copied video reuses its cache). Reads at most 3 MiB.
    Folder: BLAKE2b over the sorted image names and sizes, plus the first and last 64 KiB of 16
    images spread evenly through the folder. Adding, removing, renaming or re-saving a frame
    changes it. Not detected (accepted for speed): an edit that keeps the size and touches none
    of the sampled bytes.
    """
    path = Path(path)
    digest = hashlib.blake2b(_FINGERPRINT_VERSION, digest_size=16)
    try:
        if path.is_dir():
            images = list_images(path)
            digest.update(b"\0folder\0%d\0" % len(images))
            for image in images:
                digest.update(b"%s\0%d\0" % (image.name.encode("utf-8", "surrogateescape"), image.stat().st_size))
            step = max(1, len(images) / FOLDER_SAMPLE_FILES)
            for i in sorted({int(j * step) for j in range(min(FOLDER_SAMPLE_FILES, len(images)))}):
                _hash_windows(digest, images[i], FOLDER_SAMPLE_BYTES, middle=False)
        else:
            digest.update(b"\0file\0")
            _hash_windows(digest, path, FINGERPRINT_WINDOW, middle=True)
    except FileNotFoundError:
        raise VideoError(f"{path}: no such file or folder; {_expected_input()}") from None
    except OSError as e:
        raise VideoError(f"{path}: cannot be read for fingerprinting ({e.strerror})") from e
    return digest.hexdigest()


def _hash_windows(digest, path: Path, window: int, *, middle: bool) -> None:
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        digest.update(size.to_bytes(8, "little"))
        starts = [0, (size - window) // 2, size - window] if middle else [0, size - window]
        if size <= window * len(starts):
            digest.update(f.read())
            return
        for start in starts:
            f.seek(start)
            digest.update(f.read(window))
