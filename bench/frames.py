"""Benchmark decode, frame-cache build and random frame access against OpenCV seeking.

Generates once (into bench/out/) a long-GOP 720p H.264 drive: 60 s at 30 fps, GOP 250, moving
textured road, sensor noise and a 12-bit frame-index barcode in the top rows. Then, in one run:

- plain sequential decode (PyAV, same decoder threads as the cache build, frames not converted)
  and, for reference, OpenCV ``read()``;
- cache build throughput, as a ratio to the plain decode (target >= 0.7); decode and build are
  interleaved and repeated, and the ratio is the median of the per-pair ratios. The build is the
  product's default (chunked where the file and the CPUs allow); the sequential build
  (``workers=1``) runs beside it in the same rounds, for comparison;
- random display-frame fetch from the cache, JPEG bytes and decoded RGB, with the file's pages
  evicted first (cold, via posix_fadvise on the cache's own file only) and again warm
  (target p95 <= 10 ms);
- OpenCV ``CAP_PROP_POS_FRAMES`` seek + read on the same random frames (target >= 20x slower than
  the cache at p50), and whether each seek landed on the requested frame (read off the barcode);
- whether every cached frame shows its own index.

The machine is shared: absolute numbers are noisy, the ratios are taken within this process.

    python bench/frames.py            # table
    python bench/frames.py --json     # one JSON object
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, Iterator

import av
import cv2
import numpy as np

from annotator.media.framecache import DISPLAY_FILE, FrameCache, build_cache, open_cache
from annotator.media.video import open_source
from annotator.media.videowrite import write_h264
from annotator.core.machine import cpu_description, machine_line

OUT_DIR = Path(__file__).resolve().parent / "out"
WIDTH, HEIGHT = 1280, 720
BARCODE_BITS, BARCODE_ROWS = 12, 24  # frame index in the top 24 rows, 12 stripes of 1280/12 px
VIDEO_VERSION = 1  # bump when the content changes, so a stale bench/out file is regenerated

TARGET_BUILD_RATIO = 0.7
TARGET_FETCH_P95_MS = 10.0
TARGET_SEEK_SLOWDOWN = 20.0


def drive_frames(n: int, seed: int = 0) -> Iterator[np.ndarray]:
    """Synthetic 720p RGB frames: scrolling textured scene, moving lane dashes and car, sensor noise.

    The per-frame noise keeps the bitrate (about 2 Mbit/s) and decode cost near a real dashcam's;
    frame k carries k in a black/white barcode across the top rows.
    """
    rng = np.random.default_rng(seed)
    texture = cv2.GaussianBlur(rng.normal(0, 1, (HEIGHT, WIDTH * 3)).astype(np.float32), (0, 0), 1.0)
    scene = np.empty((HEIGHT, WIDTH * 3, 3), np.float32)
    scene[: HEIGHT // 2] = np.linspace(200, 120, HEIGHT // 2)[:, None, None] * np.array([0.8, 0.9, 1.0])
    scene[HEIGHT // 2 :] = 90
    scene = np.clip(scene + texture[:, :, None] / texture.std() * 20, 0, 255).astype(np.uint8)
    noise = [rng.integers(-6, 7, (HEIGHT, WIDTH, 1), dtype=np.int16) for _ in range(8)]
    stripe = WIDTH // BARCODE_BITS
    for k in range(n):
        offset = (k * 5) % (WIDTH * 2)
        frame = scene[:, offset : offset + WIDTH].astype(np.int16) + noise[k % 8]
        frame = np.clip(frame, 0, 255).astype(np.uint8)
        for y in range(HEIGHT // 2 + (k * 9) % 80, HEIGHT, 80):
            frame[y : y + 40, WIDTH // 2 - 8 : WIDTH // 2 + 8] = 240
        car_x = int(WIDTH / 2 + 300 * np.sin(k / 40))
        frame[400:520, car_x - 90 : car_x + 90] = (160, 30, 30)
        frame[:BARCODE_ROWS] = 0
        for bit in range(BARCODE_BITS):
            if (k >> bit) & 1:
                frame[:BARCODE_ROWS, bit * stripe : (bit + 1) * stripe] = 255
        yield frame


def read_index(rgb: np.ndarray) -> int:
    """The frame index in a (scaled) bench frame's barcode."""
    h, w = rgb.shape[:2]
    rows = rgb[: max(1, BARCODE_ROWS * h // HEIGHT * 3 // 4)]
    value = 0
    for bit in range(BARCODE_BITS):
        x0, x1 = bit * w // BARCODE_BITS, (bit + 1) * w // BARCODE_BITS
        quarter = (x1 - x0) // 4
        if rows[:, x0 + quarter : x1 - quarter].mean() > 128:
            value |= 1 << bit
    return value


def bench_video(seconds: int, fps: int, gop: int) -> tuple[Path, float | None]:
    """The benchmark video (generated on first use); returns it and the seconds generation took."""
    path = OUT_DIR / f"drive_720p_{seconds}s_{fps}fps_gop{gop}_v{VIDEO_VERSION}.mp4"
    if path.is_file():
        return path, None
    OUT_DIR.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".partial.mp4")
    started = time.perf_counter()
    write_h264(tmp, drive_frames(seconds * fps), fps, gop=gop)
    os.replace(tmp, path)  # a killed generation never leaves a short file under the final name
    return path, time.perf_counter() - started


def decode_fps(path: Path) -> tuple[float, int, float]:
    """Plain sequential PyAV decode (decoder threads as in the cache build): fps, frame count
    and CPU milliseconds a frame (all threads of this process)."""
    started, cpu = time.perf_counter(), time.process_time()
    n = 0
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        for _ in container.decode(stream):
            n += 1
    return n / (time.perf_counter() - started), n, (time.process_time() - cpu) * 1000 / n


def opencv_read_fps(path: Path) -> float:
    """OpenCV ``read()`` of every frame, the usual naive loader."""
    cap = cv2.VideoCapture(str(path))
    started = time.perf_counter()
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    return n / (time.perf_counter() - started)


def build_fps(path: Path, root: Path, workers: int | None = None) -> tuple[float, FrameCache, float]:
    """A fresh cache build (reuse off): frames per second, the cache, CPU milliseconds a frame.

    ``workers`` as ``build_cache`` takes it: None is the product's default (chunked on every
    CPU where the file allows), 1 the sequential decode."""
    source = open_source(path)
    started, cpu = time.perf_counter(), time.process_time()
    cache = build_cache(source, root, reuse=False, workers=workers)
    n = cache.n_frames
    return n / (time.perf_counter() - started), cache, (time.process_time() - cpu) * 1000 / n


def percentiles(ms: list[float]) -> dict[str, float]:
    """p50 and p95 of a list of milliseconds."""
    return {"p50_ms": float(np.percentile(ms, 50)), "p95_ms": float(np.percentile(ms, 95))}


def evict(cache_dir: Path) -> None:
    """Drop a cache's display file from the page cache (only that file, so no one else is hurt)."""
    fd = os.open(cache_dir / DISPLAY_FILE, os.O_RDONLY)
    try:
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)


def time_fetches(fetch: Callable[[int], object], frames: list[int]) -> list[float]:
    """Milliseconds of ``fetch(k)`` for each k."""
    out = []
    for k in frames:
        started = time.perf_counter()
        fetch(k)
        out.append((time.perf_counter() - started) * 1000)
    return out


def cache_fetch(root: Path, fingerprint: str, frames: list[int]) -> dict[str, dict[str, float]]:
    """Random fetch timings from a freshly opened cache: cold then warm, bytes and decoded."""
    result = {}
    for temperature in ("cold", "warm"):
        for kind in ("jpeg", "array"):
            if temperature == "cold":
                evict(root / fingerprint)  # before opening: pages mapped by a reader are not dropped
            cache = open_cache(root, fingerprint)
            fetch = cache.display_jpeg if kind == "jpeg" else cache.display_frame
            result[f"{kind}_{temperature}"] = percentiles(time_fetches(fetch, frames))
            cache.close()
    return result


def opencv_seeks(path: Path, frames: list[int]) -> tuple[dict[str, float], int]:
    """OpenCV seek + read timings on ``frames`` (one capture, like a scrubbing UI) and how many were exact."""
    cap = cv2.VideoCapture(str(path))
    times, exact = [], 0
    for k in frames:
        started = time.perf_counter()
        cap.set(cv2.CAP_PROP_POS_FRAMES, k)
        ok, bgr = cap.read()
        times.append((time.perf_counter() - started) * 1000)
        exact += bool(ok) and read_index(bgr[:, :, ::-1]) == k
    cap.release()
    return percentiles(times), exact


def cached_frames_exact(cache: FrameCache) -> int:
    """How many cached display frames show their own index (all of them, decoded from JPEG)."""
    return sum(read_index(cache.display_frame(k)) == k for k in range(cache.n_frames))


def run(seconds: int, reps: int, fetches: int, seeks: int) -> dict:
    """All measurements, as one dict."""
    fps, gop = 30, 250
    path, generated_s = bench_video(seconds, fps, gop)
    load_before = os.getloadavg()[0]
    decode, build, ratios, decode_cpu, build_cpu = [], [], [], [], []
    seq_build, seq_ratios, seq_cpu = [], [], []
    with tempfile.TemporaryDirectory(prefix="scenemark-bench-") as tmp:
        root = Path(tmp)
        n = 0
        for rep in range(reps):
            d, n, d_cpu = decode_fps(path)
            # The default build and the sequential one, in alternating order, each against the
            # plain decode just before them.
            for workers in (None, 1) if rep % 2 == 0 else (1, None):
                b, cache, b_cpu = build_fps(path, root, workers)
                if workers is None:
                    meta = cache.meta
                    build.append(b)
                    build_cpu.append(b_cpu)
                    ratios.append(b / d)
                else:
                    seq_build.append(b)
                    seq_cpu.append(b_cpu)
                    seq_ratios.append(b / d)
                cache.close()
            decode.append(d)
            decode_cpu.append(d_cpu)
        cache = open_cache(root, meta.fingerprint)  # the default build's, as the fetches below use
        cv_read = opencv_read_fps(path)
        # No cache may be open during the fetch timing: mapped pages cannot be evicted.
        fingerprint, n_cached = cache.fingerprint, cache.n_frames
        frames = np.random.default_rng(0).integers(0, n_cached, fetches).tolist()
        fetch = cache_fetch(root, fingerprint, frames)
        seek_times, seek_exact = opencv_seeks(path, frames[:seeks])
        cache = open_cache(root, fingerprint)
        exact = cached_frames_exact(cache)
        cache_bytes = sum(p.stat().st_size for p in cache.path.iterdir())
        cache.close()
    slowdown = seek_times["p50_ms"] / fetch["array_cold"]["p50_ms"]
    return {
        "video": {
            "path": str(path),
            "frames": n,
            "size": [WIDTH, HEIGHT],
            "fps": fps,
            "gop": gop,
            "mbytes": round(path.stat().st_size / 1e6, 2),
            "generated_s": generated_s,
        },
        "load_average_1min": {"before": load_before, "after": os.getloadavg()[0]},
        "decode_fps": {"pyav_median": statistics.median(decode), "pyav_runs": decode, "opencv_read": cv_read},
        "cpu_ms_per_frame": {
            "decode_median": statistics.median(decode_cpu),
            "build_median": statistics.median(build_cpu),
            "build_sequential_median": statistics.median(seq_cpu),
        },
        "build": {
            "decode": meta.decode,
            "decode_workers": meta.decode_workers,
            "fps_median": statistics.median(build),
            "fps_runs": build,
            "ratio_to_decode_median": statistics.median(ratios),
            "ratio_runs": ratios,
            "ratio_to_opencv_read": statistics.median(build) / cv_read,
            "frames_cached": n_cached,
            "cache_mbytes": round(cache_bytes / 1e6, 1),
            "target_ratio": TARGET_BUILD_RATIO,
            "meets_target": statistics.median(ratios) >= TARGET_BUILD_RATIO,
        },
        "build_sequential": {
            "fps_median": statistics.median(seq_build),
            "fps_runs": seq_build,
            "ratio_to_decode_median": statistics.median(seq_ratios),
            "ratio_runs": seq_ratios,
        },
        "fetch": {
            **fetch,
            "n": fetches,
            "target_p95_ms": TARGET_FETCH_P95_MS,
            "meets_target": max(v["p95_ms"] for v in fetch.values()) <= TARGET_FETCH_P95_MS,
        },
        "opencv_seek": {
            **seek_times,
            "n": seeks,
            "exact": seek_exact,
            "slowdown_vs_cache_p50": slowdown,
            "target_slowdown": TARGET_SEEK_SLOWDOWN,
            "meets_target": slowdown >= TARGET_SEEK_SLOWDOWN,
        },
        "cache_frames_exact": {"exact": exact, "of": n_cached},
    }


def print_table(r: dict) -> None:
    """The results as a human-readable table."""
    v, b, f, s = r["video"], r["build"], r["fetch"], r["opencv_seek"]
    yes = {True: "yes", False: "NO"}
    print(f"video: {v['path']} ({v['frames']} frames {v['size'][0]}x{v['size'][1]}, GOP {v['gop']}, {v['mbytes']} MB)")
    if v["generated_s"] is not None:
        print(f"  (generated in {v['generated_s']:.1f} s)")
    load = r["load_average_1min"]
    print(f"load average (1 min): {load['before']:.2f} before, {load['after']:.2f} after -- noisy machine, read ratios")
    print()
    print(f"{'measure':44s} {'value':>22s}   target")
    runs = ", ".join(f"{x:.0f}" for x in r["decode_fps"]["pyav_runs"])
    print(f"{'plain decode, PyAV (fps, median)':44s} {r['decode_fps']['pyav_median']:22.0f}   runs {runs}")
    print(f"{'plain decode, OpenCV read() (fps)':44s} {r['decode_fps']['opencv_read']:22.0f}")
    runs = ", ".join(f"{x:.0f}" for x in b["fps_runs"])
    how = f"{b['decode']}, {b['decode_workers']} thread{'s' if b['decode_workers'] > 1 else ''}"
    print(f"{'cache build (fps, median)':44s} {b['fps_median']:22.0f}   {how}; runs {runs}")
    ratios = ", ".join(f"{x:.2f}" for x in b["ratio_runs"])
    print(
        f"{'cache build / plain decode (median)':44s} {b['ratio_to_decode_median']:22.2f}   "
        f">= {b['target_ratio']}: {yes[b['meets_target']]} (runs {ratios})"
    )
    q = r["build_sequential"]
    ratios = ", ".join(f"{x:.2f}" for x in q["ratio_runs"])
    print(f"{'  the sequential build (workers=1) / decode':44s} {q['ratio_to_decode_median']:22.2f}   runs {ratios}")
    print(f"{'cache build / OpenCV read()':44s} {b['ratio_to_opencv_read']:22.2f}")
    cpu = r["cpu_ms_per_frame"]
    print(
        f"{'CPU ms a frame, decode / build / sequential':44s} {cpu['decode_median']:6.2f} / {cpu['build_median']:5.2f} / "
        f"{cpu['build_sequential_median']:5.2f}   all threads (medians)"
    )
    print(f"{'cache size (MB)':44s} {b['cache_mbytes']:22.1f}")
    for key, label in [
        ("jpeg_cold", "fetch JPEG bytes, cold"),
        ("jpeg_warm", "fetch JPEG bytes, warm"),
        ("array_cold", "fetch decoded RGB, cold"),
        ("array_warm", "fetch decoded RGB, warm"),
    ]:
        p = f[key]
        target = f"p95 <= {f['target_p95_ms']:g}"
        print(f"{label + ' (p50 / p95 ms)':44s} {p['p50_ms']:10.3f} / {p['p95_ms']:9.3f}   {target}")
    print(f"{'  all fetches within target':44s} {yes[f['meets_target']]:>22s}   (n = {f['n']} each)")
    print(f"{'OpenCV seek + read (p50 / p95 ms)':44s} {s['p50_ms']:10.1f} / {s['p95_ms']:9.1f}   (n = {s['n']})")
    print(
        f"{'OpenCV seek p50 / cache RGB cold p50':44s} {s['slowdown_vs_cache_p50']:21.0f}x   "
        f">= {s['target_slowdown']:g}x: {yes[s['meets_target']]}"
    )
    print(f"{'OpenCV seeks on the requested frame':44s} {s['exact']:>15d} of {s['n']:<4d}")
    c = r["cache_frames_exact"]
    print(f"{'cached frames showing their own index':44s} {c['exact']:>15d} of {c['of']:<4d}")


def main(argv: list[str] | None = None) -> int:
    """Command-line entry: run everything, print a table or one JSON object."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    parser.add_argument("--seconds", type=int, default=60, help="length of the generated video (default 60)")
    parser.add_argument("--reps", type=int, default=5, help="interleaved decode/build pairs (default 5)")
    parser.add_argument("--fetches", type=int, default=500, help="random cache fetches per kind (default 500)")
    parser.add_argument("--seeks", type=int, default=30, help="random OpenCV seeks (default 30; ~0.5 s each)")
    args = parser.parse_args(argv)
    for name in ("seconds", "reps", "fetches", "seeks"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be at least 1")
    if args.seeks > args.fetches:
        parser.error("--seeks cannot exceed --fetches (the seeks reuse the fetched frames)")
    result = run(args.seconds, args.reps, args.fetches, args.seeks)
    result["cpu"] = cpu_description()  # figures from different boxes are never compared blind
    if not args.json:
        print(machine_line(result["cpu"]))
    if args.json:
        print(json.dumps(result))
    else:
        print_table(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
