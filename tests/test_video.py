"""Frame sources: sequential frame-exact decode, image folders, fingerprints and every input error."""

from __future__ import annotations

import fractions
import os
import struct
from pathlib import Path

import av
import cv2
import numpy as np
import pytest

from annotator.media.video import (
    DEFAULT_FPS,
    I420,
    DecodeStats,
    VideoError,
    downscale,
    fingerprint,
    fit_within,
    i420_from_rgb,
    list_images,
    open_source,
    rgb_from_i420,
)
from annotator.media.videowrite import write_h264

BARCODE_BITS = 10  # frame indices 0..1023
W, H = 320, 192  # small, even, not the display box's aspect ratio


def barcode_frame(k: int, width: int = W, height: int = H) -> np.ndarray:
    """An RGB frame showing index ``k`` as BARCODE_BITS wide black/white vertical stripes."""
    frame = np.zeros((height, width, 3), np.uint8)
    for bit in range(BARCODE_BITS):
        if (k >> bit) & 1:
            frame[:, bit * width // BARCODE_BITS : (bit + 1) * width // BARCODE_BITS] = 255
    return frame


def read_barcode(rgb: np.ndarray) -> int:
    """The index a (possibly compressed and resized) barcode frame shows."""
    h, w = rgb.shape[:2]
    value = 0
    for bit in range(BARCODE_BITS):
        x0, x1 = bit * w // BARCODE_BITS, (bit + 1) * w // BARCODE_BITS
        quarter = (x1 - x0) // 4
        if rgb[h // 4 : 3 * h // 4, x0 + quarter : x1 - quarter].mean() > 128:
            value |= 1 << bit
    return value


def write_barcode_video(path: Path, n: int, *, first: int = 0, gop: int = 250, fps: float = 30) -> Path:
    """A long-GOP H.264 file whose frame k shows index ``first + k``."""
    write_h264(path, (barcode_frame(first + k) for k in range(n)), fps, gop=gop)
    return path


def write_vfr_barcode_video(path: Path, n: int) -> Path:
    """A variable-frame-rate H.264 mp4 (frame k shows k): runs of 30 frames alternate 1 and 3 ticks apart.

    OpenCV maps CAP_PROP_POS_FRAMES to a time through the average frame rate, so on such a file
    its seek lands on the wrong frame.
    """
    tick = fractions.Fraction(1, 30)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=30)
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        stream.codec_context.time_base = tick
        stream.options = {"g": "250", "keyint_min": "250", "sc_threshold": "0"}
        pts = 0
        for k in range(n):
            frame = av.VideoFrame.from_ndarray(barcode_frame(k), format="rgb24")
            frame.pts, frame.time_base = pts, tick
            pts += 1 if (k // 30) % 2 == 0 else 3
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


class NoSeekContainer:
    """Wraps a PyAV container; any seek fails the test (frame k must come from a sequential decode)."""

    def __init__(self, container):
        self._container = container

    def seek(self, *args, **kwargs):
        raise AssertionError("the container was asked to seek")

    def __getattr__(self, name):
        return getattr(self._container, name)

    def __enter__(self):
        self._container.__enter__()
        return self

    def __exit__(self, *exc):
        return self._container.__exit__(*exc)


def forbid_seeking(monkeypatch) -> list[str]:
    """PyAV containers refuse to seek and OpenCV's VideoCapture cannot be used at all.

    Returns the list of paths PyAV opens from now on, to show the decode went through the guard.
    """
    real_open = av.open
    opened: list[str] = []

    def guarded_open(path, *args, **kwargs):
        opened.append(str(path))
        return NoSeekContainer(real_open(path, *args, **kwargs))

    monkeypatch.setattr(av, "open", guarded_open)

    def no_capture(*args, **kwargs):
        raise AssertionError("cv2.VideoCapture was used")

    monkeypatch.setattr(cv2, "VideoCapture", no_capture)
    return opened


def opencv_seek_reads(path: Path, frames: list[int]) -> dict[int, int | None]:
    """What OpenCV's CAP_PROP_POS_FRAMES seek + read shows at each frame (None: read failed)."""
    cap = cv2.VideoCapture(str(path))
    shown = {}
    for k in frames:
        cap.set(cv2.CAP_PROP_POS_FRAMES, k)
        ok, bgr = cap.read()
        shown[k] = read_barcode(bgr[:, :, ::-1]) if ok else None
    cap.release()
    return shown


@pytest.fixture(scope="module")
def long_gop_video(tmp_path_factory) -> Path:
    return write_barcode_video(tmp_path_factory.mktemp("video") / "long_gop.mp4", 300)


def test_barcode_round_trip_on_raw_frames():
    assert [read_barcode(barcode_frame(k)) for k in (0, 1, 299, 512, 1023)] == [0, 1, 299, 512, 1023]


def test_open_video_reports_what_the_container_says(long_gop_video):
    src = open_source(long_gop_video)
    assert (src.name, src.kind, src.fps, src.fps_origin) == ("long_gop.mp4", "video", 30.0, "container")
    assert (src.width, src.height, src.frame_count_hint) == (W, H, 300)
    assert src.fingerprint == fingerprint(long_gop_video)
    assert open_source(long_gop_video, fps=12.5).fps == 12.5
    assert open_source(long_gop_video, fps=12.5).fps_origin == "given"


def test_sequential_decode_is_frame_exact_across_a_long_gop_without_seeking(long_gop_video, monkeypatch):
    opened = forbid_seeking(monkeypatch)
    src = open_source(long_gop_video)
    shown = [read_barcode(frame) for frame in src]
    assert shown == list(range(300))
    assert opened and set(opened) == {str(long_gop_video)}


def test_opencv_sequential_read_agrees_on_frame_numbering(long_gop_video):
    # An independent decoder: "frame k" means the same thing to both.
    cap = cv2.VideoCapture(str(long_gop_video))
    shown = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        shown.append(read_barcode(bgr[:, :, ::-1]))
    assert shown == list(range(300))


def test_variable_frame_rate_decodes_exactly_where_opencv_seeking_is_wrong(tmp_path, monkeypatch):
    path = write_vfr_barcode_video(tmp_path / "vfr.mp4", 300)
    seeks = opencv_seek_reads(path, [10, 100, 270, 283, 299])
    wrong = {k: got for k, got in seeks.items() if got != k}
    assert wrong, f"OpenCV seeking was exact on the VFR file ({seeks}); this test's premise no longer holds"
    forbid_seeking(monkeypatch)
    assert [read_barcode(f) for f in open_source(path)] == list(range(300))


def test_iter_resized_gives_every_size_from_one_decode(long_gop_video):
    stats = DecodeStats()
    shapes = set()
    shown = []
    for small, odd, big in open_source(long_gop_video).iter_resized([(160, 96), (101, 57), (640, 384)], stats):
        shapes.add((small.shape, odd.shape, big.shape, small.dtype.name))
        shown.append((read_barcode(small), read_barcode(odd), read_barcode(big)))
    assert shapes == {((96, 160, 3), (57, 101, 3), (384, 640, 3), "uint8")}
    assert shown == [(k, k, k) for k in range(300)]
    assert (stats.frames, stats.skipped_packets) == (300, 0)


def test_scaled_colours_match_a_full_frame_conversion(tmp_path):
    colour = np.zeros((64, 96, 3), np.uint8)
    colour[:] = (200, 60, 30)
    path = tmp_path / "flat.mp4"
    write_h264(path, [colour] * 3, 10, crf=10)
    full, half = next(open_source(path).iter_resized([(96, 64), (48, 32)]))
    assert np.abs(full.astype(int) - (200, 60, 30)).max() <= 4
    assert np.abs(half.astype(int) - full[:32, :48]).max() <= 2


def test_other_pixel_formats_go_through_swscale(tmp_path):
    # 4:4:4 H.264 is not the 4:2:0 fast path; colours and frame order must still be right.
    path = tmp_path / "yuv444.mkv"
    flat = np.zeros((H, W, 3), np.uint8)
    flat[:] = (40, 170, 220)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=10)
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv444p"
        for frame in [barcode_frame(k) for k in range(12)] + [flat]:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    frames = [small for _, small in open_source(path).iter_resized([(W, H), (64, 64)])]
    assert [read_barcode(f) for f in frames[:12]] == list(range(12))
    assert np.abs(frames[12].astype(int) - (40, 170, 220)).max() <= 4


def test_i420_output_is_the_decoders_planes_and_converts_like_the_rgb_output(long_gop_video):
    sizes = [(320, 192), (64, 64)]
    for k, ((planes, rgb_small), (rgb_display, rgb_small_too)) in enumerate(
        zip(
            open_source(long_gop_video).iter_resized(sizes, formats=["i420", "rgb"]),
            open_source(long_gop_video).iter_resized(sizes),
        )
    ):
        assert isinstance(planes, I420)
        assert (planes.y.shape, planes.u.shape, planes.v.shape) == ((192, 320), (96, 160), (96, 160))
        assert 16 <= planes.y.min() and planes.y.max() <= 235  # limited range, as decoded
        np.testing.assert_array_equal(rgb_from_i420(planes, (320, 192)), rgb_display)
        np.testing.assert_array_equal(rgb_small, rgb_small_too)
        assert read_barcode(rgb_from_i420(planes, (101, 57))) == k  # odd sizes convert and crop
        if k == 4:
            break


def test_i420_of_non_fast_path_frames_and_images_round_trips_through_rgb(tmp_path):
    flat = np.zeros((H, W, 3), np.uint8)
    flat[:] = (40, 170, 220)
    planes = i420_from_rgb(flat)
    assert (planes.y.shape, planes.u.shape) == ((H, W), (H // 2, W // 2))
    assert np.abs(rgb_from_i420(planes, (W, H)).astype(int) - flat).max() <= 2
    write_image(tmp_path / "0.png", 7)
    ((planes,),) = list(open_source(tmp_path).iter_resized([(W, H)], formats=["i420"]))
    assert read_barcode(rgb_from_i420(planes, (W, H))) == 7


def test_i420_needs_even_sizes_and_known_formats(long_gop_video):
    source = open_source(long_gop_video)
    with pytest.raises(ValueError, match="even width and height"):
        next(source.iter_resized([(101, 57)], formats=["i420"]))
    with pytest.raises(ValueError, match="'rgb' or 'i420'"):
        next(source.iter_resized([(64, 64)], formats=["bgr"]))
    with pytest.raises(ValueError, match="one format per size"):
        next(source.iter_resized([(64, 64)], formats=["rgb", "rgb"]))


def write_image(path: Path, k: int, size: tuple[int, int] = (W, H)) -> None:
    """Save barcode frame ``k`` as an image file (format from the suffix)."""
    bgr = cv2.cvtColor(barcode_frame(k, *size), cv2.COLOR_RGB2BGR)
    assert cv2.imwrite(str(path), bgr)


def test_image_folder_sorts_by_name_with_numbers_as_numbers(tmp_path):
    names = {"f10.png": 10, "f2.PNG": 2, "f1.jpg": 1, "f0.jpeg": 0, "f11.JPG": 11}
    for name, k in names.items():
        write_image(tmp_path / name, k)
    (tmp_path / ".f3.png").write_bytes(b"hidden resource fork")  # skipped: hidden
    (tmp_path / "notes.txt").write_text("not a frame")
    (tmp_path / "sub").mkdir()
    write_image(tmp_path / "sub" / "f5.png", 5)  # skipped: not directly in the folder
    src = open_source(tmp_path)
    assert [p.name for p in src.image_files] == ["f0.jpeg", "f1.jpg", "f2.PNG", "f10.png", "f11.JPG"]
    assert (src.kind, src.name, src.width, src.height, src.frame_count_hint) == ("images", tmp_path.name, W, H, 5)
    assert (src.fps, src.fps_origin) == (DEFAULT_FPS, "default")
    assert [read_barcode(f) for f in src] == [0, 1, 2, 10, 11]
    assert open_source(tmp_path, fps=2).fps == 2.0


def test_zero_padded_names_sort_as_text(tmp_path):
    for k in (9, 10, 0, 100):
        write_image(tmp_path / f"{k:06d}.png", k)
    assert [p.name for p in list_images(tmp_path)] == ["000000.png", "000009.png", "000010.png", "000100.png"]


def test_image_folder_of_differing_sizes_fails_at_the_odd_image(tmp_path):
    write_image(tmp_path / "a.png", 0)
    write_image(tmp_path / "b.png", 1, size=(160, 96))
    src = open_source(tmp_path)
    with pytest.raises(VideoError, match=r"b\.png: image 1 is 160x96, expected 320x192"):
        list(src)


def test_unreadable_image_mid_folder_names_the_file(tmp_path):
    write_image(tmp_path / "a.png", 0)
    (tmp_path / "b.jpg").write_text("not a jpeg")
    src = open_source(tmp_path)
    with pytest.raises(VideoError, match=r"b\.jpg: not a readable image; expected a JPEG or PNG"):
        list(src)


# --- errors ---------------------------------------------------------------------------------

EXPECTED = r"expected a video file \(mp4, avi, mov, mkv, \.\.\.\) or a folder of images \(jpg, jpeg, png\)"


def test_missing_path(tmp_path):
    with pytest.raises(VideoError, match=r"nothere\.mp4: no such file or folder; " + EXPECTED):
        open_source(tmp_path / "nothere.mp4")


def test_empty_file(tmp_path):
    (tmp_path / "empty.mp4").write_bytes(b"")
    with pytest.raises(VideoError, match=r"empty\.mp4: file is empty \(0 bytes\); " + EXPECTED):
        open_source(tmp_path / "empty.mp4")


def test_text_renamed_mp4(tmp_path):
    (tmp_path / "notes.mp4").write_text("this is a shopping list, not a video\n" * 20)
    with pytest.raises(VideoError, match=r"notes\.mp4: not a video FFmpeg can read \(.+\); " + EXPECTED):
        open_source(tmp_path / "notes.mp4")


def test_not_a_regular_file(tmp_path):
    os.mkfifo(tmp_path / "pipe.mp4")  # opening it would block forever
    with pytest.raises(VideoError, match=r"pipe\.mp4: not a regular file or folder; " + EXPECTED):
        open_source(tmp_path / "pipe.mp4")


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads files whatever their permissions")
def test_unreadable_file(tmp_path):
    path = write_barcode_video(tmp_path / "locked.mp4", 3)
    path.chmod(0)
    with pytest.raises(VideoError, match=r"locked\.mp4: file cannot be read \(Permission denied\)"):
        open_source(path)


def test_folder_without_images(tmp_path):
    (tmp_path / "readme.txt").write_text("frames went elsewhere")
    with pytest.raises(VideoError, match=r"folder holds no images; " + EXPECTED):
        open_source(tmp_path)


def test_single_image_is_not_a_video(tmp_path):
    write_image(tmp_path / "000000.jpg", 0)
    with pytest.raises(VideoError, match=r"000000\.jpg: a single image; pass the folder that holds the frames"):
        open_source(tmp_path / "000000.jpg")


def test_container_without_video_stream(tmp_path):
    path = tmp_path / "nothing.mp4"
    with av.open(str(path), "w") as container:  # header and index, no samples: no usable stream
        stream = container.add_stream("libx264", rate=30)
        stream.width, stream.height, stream.pix_fmt = 64, 64, "yuv420p"
        container.start_encoding()
    with pytest.raises(VideoError, match=r"nothing\.mp4: holds no video stream; " + EXPECTED):
        open_source(path)


def zero_mdat(path: Path) -> None:
    """Overwrite the coded frames of an mp4 (its mdat payload) with zeros, keeping the index."""
    data = bytearray(path.read_bytes())
    pos = 0
    while pos < len(data):
        size, kind = struct.unpack(">I4s", data[pos : pos + 8])
        if kind == b"mdat":
            data[pos + 8 : pos + size] = bytes(size - 8)
        pos += size
    path.write_bytes(bytes(data))


def test_zero_decodable_frames(tmp_path):
    path = write_barcode_video(tmp_path / "blank.mp4", 10)
    zero_mdat(path)
    with pytest.raises(VideoError, match=r"blank\.mp4: no decodable frames; " + EXPECTED):
        open_source(path)


@pytest.mark.parametrize("bad", [0, -3, float("nan"), float("inf"), "fast"])
def test_bad_fps(long_gop_video, bad):
    with pytest.raises(VideoError, match=r"fps must be a positive number, got "):
        open_source(long_gop_video, fps=bad)


def test_video_deleted_after_opening(tmp_path):
    path = write_barcode_video(tmp_path / "gone.mp4", 3)
    src = open_source(path)
    path.unlink()
    with pytest.raises(VideoError, match=r"gone\.mp4: cannot be opened as a video"):
        list(src)


# --- sizes ----------------------------------------------------------------------------------


def test_fit_within_keeps_aspect_never_upscales_and_stays_even():
    box = (640, 360)
    assert fit_within((1280, 720), box) == (640, 360)
    assert fit_within((960, 540), box) == (640, 360)
    assert fit_within((640, 480), box) == (480, 360)
    assert fit_within((1080, 1920), box) == (202, 360)
    assert fit_within((320, 192), box) == (320, 192)
    assert fit_within((7, 5), box) == (6, 4)
    with pytest.raises(ValueError, match="size box must be at least 2x2"):
        fit_within((640, 360), (1, 100))


def test_downscale_area_averages_integer_factors():
    tile = (np.arange(16, dtype=np.uint8) * 10).reshape(4, 4)
    assert downscale(tile, (2, 2)).tolist() == [[25, 45], [105, 125]]
    big = (np.arange(36, dtype=np.uint8) * 7).reshape(6, 6)
    assert downscale(big, (2, 2)).tolist() == [[49, 70], [175, 196]]
    assert downscale(big, (6, 6)) is big


def test_downscale_large_factor_averages_instead_of_sampling():
    # A one-pixel checkerboard shrunk 5x must come out mid-grey, not black or white.
    checker = ((np.indices((100, 160)).sum(axis=0) % 2) * 255).astype(np.uint8)
    small = downscale(checker, (32, 20))
    assert small.shape == (20, 32)
    assert 100 <= small.min() and small.max() <= 155


# --- fingerprints ---------------------------------------------------------------------------


def test_fingerprint_ignores_name_and_mtime_but_not_content(tmp_path):
    path = write_barcode_video(tmp_path / "a.mp4", 20)
    fp = fingerprint(path)
    assert len(fp) == 32 and int(fp, 16) >= 0
    copy = tmp_path / "copy of a.mp4"
    copy.write_bytes(path.read_bytes())
    os.utime(copy, (1_000_000, 1_000_000))
    assert fingerprint(copy) == fp
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, one byte different
    copy.write_bytes(bytes(data))
    assert fingerprint(copy) != fp
    copy.write_bytes(path.read_bytes() + b"\0")
    assert fingerprint(copy) != fp


def test_fingerprint_of_a_large_file_samples_three_windows(tmp_path):
    mib = 1 << 20
    data = bytearray(np.random.default_rng(0).integers(0, 256, 8 * mib, dtype=np.uint8).tobytes())
    path = tmp_path / "big.bin"
    path.write_bytes(bytes(data))
    fp = fingerprint(path)
    for offset, seen in [(10, True), (4 * mib - mib // 2 + 5, True), (8 * mib - 1, True), (2 * mib, False)]:
        changed = bytearray(data)
        changed[offset] ^= 1
        path.write_bytes(bytes(changed))
        assert (fingerprint(path) != fp) is seen, offset


def test_fingerprint_of_a_folder(tmp_path):
    for k in range(3):
        write_image(tmp_path / f"{k:03d}.png", k)
    fp = fingerprint(tmp_path)
    (tmp_path / "unrelated.txt").write_text("ignored")
    assert fingerprint(tmp_path) == fp
    (tmp_path / "002.png").rename(tmp_path / "003.png")
    renamed = fingerprint(tmp_path)
    assert renamed != fp
    write_image(tmp_path / "003.png", 7)  # re-saved frame
    assert fingerprint(tmp_path) not in (fp, renamed)


def test_fingerprint_of_missing_path(tmp_path):
    with pytest.raises(VideoError, match=r"nope\.mp4: no such file or folder"):
        fingerprint(tmp_path / "nope.mp4")


# ----------------------------------------------------------------------------- odd but valid inputs


def _write_with(path: Path, frames: list[np.ndarray], *, rotation: int | None = None, pix_fmt: str = "yuv420p") -> Path:
    container = av.open(str(path), "w")
    stream = container.add_stream("libx264", rate=30)
    stream.height, stream.width = frames[0].shape[:2]
    stream.pix_fmt = pix_fmt
    if rotation is not None:
        stream.set_display_rotation(rotation)  # a display matrix, as phones write for portrait video
    for f in frames:
        for packet in stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
            container.mux(packet)
    for packet in stream.encode():
        container.mux(packet)
    container.close()
    return path


def _marked_frame(w: int = 320, h: int = 180) -> np.ndarray:
    frame = np.zeros((h, w, 3), np.uint8)
    frame[: h // 4, : w // 5] = (255, 255, 255)  # a bright top-left block shows the orientation
    return frame


@pytest.mark.parametrize("rotation", [90, 180, 270])
def test_rotation_metadata_is_honoured_like_a_player(tmp_path: Path, rotation: int) -> None:
    path = _write_with(tmp_path / "rot.mp4", [_marked_frame()] * 3, rotation=rotation)
    source = open_source(path)
    assert source.rotation == rotation
    assert (source.width, source.height) == ((180, 320) if rotation % 180 else (320, 180))
    ours = next(iter(source))
    cap = cv2.VideoCapture(str(path))  # OpenCV applies the display matrix by default
    ok, bgr = cap.read()
    cap.release()
    assert ok and ours.shape == bgr.shape
    assert np.abs(ours.astype(int) - cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(int)).mean() < 3
    (small,) = next(source.iter_resized([(source.width // 2, source.height // 2)]))
    assert small.shape == (source.height // 2, source.width // 2, 3)


def test_portrait_odd_sized_and_4k_videos_decode_at_their_size(tmp_path: Path) -> None:
    portrait = open_source(_write_with(tmp_path / "p.mp4", [barcode_frame(k, 180, 320) for k in range(4)]))
    assert (portrait.width, portrait.height) == (180, 320)
    assert [read_barcode(f) for f in portrait] == [0, 1, 2, 3]
    odd = open_source(_write_with(tmp_path / "o.mp4", [barcode_frame(k, 333, 197) for k in range(4)], pix_fmt="yuv444p"))
    assert (odd.width, odd.height) == (333, 197)
    assert [read_barcode(f) for (f,) in odd.iter_resized([(111, 65)])] == [0, 1, 2, 3]
    uhd = open_source(_write_with(tmp_path / "u.mp4", [barcode_frame(k, 3840, 2160) for k in range(3)]))
    assert (uhd.width, uhd.height) == (3840, 2160)
    assert [read_barcode(f) for (f,) in uhd.iter_resized([(640, 360)])] == [0, 1, 2]
