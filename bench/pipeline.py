"""A 20-minute 30 fps 720p drive (36,924 frames, generated) through decode → embed → DS → labels.

Stages, each timed on its own and reported in frames/s:
  1. decode into the frame cache (one sequential decode: display JPEGs + the 224x224 model array)
  2. embed every frame with the `paper` preset encoder (AlexNet-128 at 224x224; weights do not
     change the speed, so a freshly initialised encoder is used)
  3. DS of every frame against every frame (the training video is the video itself)
  4. SCPs (typical frames chosen automatically from anchor segments) and argmin labels
Also one measured training step for each preset. Target: stages 1-4 ≤ 4 minutes on this 2-core CPU
(the paper: 50 ms a frame for features alone on a GTX 1080, about 31 minutes).

    python bench/pipeline.py [--minutes 20.5] [--json]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import av
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]

from annotator.core.anchors import Anchor, reference_labels
from annotator.media.framecache import build_cache
from annotator.media.video import open_source
from annotator.media.videowrite import write_h264
from annotator.method.ds import ds_histograms
from annotator.method.embed import embed_frames
from annotator.method.labelling import build_profiles, label_frames
from annotator.method.model import build_encoder
from annotator.method.train import TrainConfig, resolve_precision, train
from annotator.core.machine import cpu_description, machine_line

# The 720p test-pattern drive of bench/frames.py (textured scroll, lane dashes, a car, sensor noise).
_spec = importlib.util.spec_from_file_location("bench_frames", ROOT / "bench" / "frames.py")
bench_frames = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench_frames)

FPS = 30
N_FRAMES = 36_924  # the paper's video
TARGET_SECONDS = 240.0
CODES = ["SR", "TR", "AT"]


SEGMENT_FRAMES = (1000, 4000)  # the looped input's segment: a divisor of the frame count in this range


def segment_length(n_frames: int, bounds: tuple[int, int] = SEGMENT_FRAMES) -> int:
    """The largest divisor of ``n_frames`` within ``bounds``, or ``n_frames`` itself (no loop)."""
    lo, hi = bounds
    for k in range(min(hi, n_frames), lo - 1, -1):
        if n_frames % k == 0:
            return k
    return n_frames


def looped_copy(segment: Path, out: Path, repeats: int) -> int:
    """``out``: the H.264 packets of ``segment`` ``repeats`` times over, timestamps shifted, no
    re-encode (stream copy). The segment starts on a keyframe and references nothing outside
    itself, so every copy decodes exactly as the first. Returns the frames written."""
    with av.open(str(segment)) as first:
        stream = first.streams.video[0]
        n, ticks = stream.frames, round(1 / (stream.average_rate * stream.time_base))
    written = 0
    with av.open(str(out), "w") as dst:
        out_stream = None
        for r in range(repeats):
            with av.open(str(segment)) as src:  # a muxed packet is consumed: demux afresh each time
                video = src.streams.video[0]
                if out_stream is None:
                    out_stream = dst.add_stream_from_template(video)
                for packet in src.demux(video):
                    if packet.dts is None:  # the demuxer's flush packet
                        continue
                    packet.pts += r * n * ticks
                    packet.dts += r * n * ticks
                    packet.stream = out_stream
                    dst.mux(packet)
                    written += 1
    return written


def bench_video(n_frames: int) -> tuple[Path, float | None]:
    """The 720p input (kept in bench/out). Generating and encoding 36,924 frames took over 17
    minutes on a box without AMX, so a segment of 1,000-4,000 frames is encoded once and its
    packets are repeated; decode, embedding and DS cost the same per frame either way."""
    path = bench_frames.OUT_DIR / f"pipeline_720p_{n_frames}f_{FPS}fps_gop250_v2.mp4"
    if path.is_file():
        return path, None
    path.parent.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    seg = segment_length(n_frames)
    segment = path.with_suffix(".segment.mp4")
    write_h264(segment, bench_frames.drive_frames(seg), FPS, gop=250, preset="superfast", crf=26)
    tmp = path.with_suffix(".partial.mp4")
    if seg == n_frames:
        os.replace(segment, tmp)
    else:
        looped_copy(segment, tmp, n_frames // seg)
        segment.unlink()
    os.replace(tmp, path)
    return path, time.perf_counter() - t


def encoder_flops(model, size: int) -> int:
    """FLOPs of one frame through ``model`` at ``size`` px (torch's FlopCounterMode: 2 per MAC)."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with torch.inference_mode(), counter:
        model(torch.zeros(1, 3, size, size))
    return int(counter.get_total_flops())


def matmul_gflops(precision: str, n: int = 2048, reps: int = 10) -> float:
    """GFLOP/s of the fastest of ``reps`` n x n matmuls in ``precision`` ("fp32" or "bf16"): the
    ceiling the encoder's convolutions (im2col matmuls in oneDNN) approach on this CPU. The
    fastest, not the median: a floor needs the best rate the CPU reaches, and on a shared box the
    median read 36.9 GFLOP/s where the embedding itself reached 59.7 (AMD EPYC, 2026-12-18)."""
    dtype = torch.bfloat16 if precision == "bf16" else torch.float32
    a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
    a @ b
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t)
    return 2 * n ** 3 / min(times) / 1e9


def step_seconds(preset: str, frames: np.ndarray, anchors: list[int], steps: int = 4) -> float:
    """Median seconds of a training step (after one warm-up step) for a preset."""
    make = TrainConfig.paper if preset == "paper" else TrainConfig.fast
    # Window pairing for both: the fast preset's category pairing needs labelled anchors, and a step
    # draws the same number of images of the same size either way.
    config = make(fps=FPS, steps=steps + 1, pairing="window")
    times: list[float] = []
    last = [time.perf_counter()]

    def progress(step: int, total: int, loss: float, eta: float) -> None:
        now = time.perf_counter()
        if step > 1:
            times.append(now - last[0])
        last[0] = now

    with tempfile.TemporaryDirectory() as out:
        train(frames, anchors, config, out_dir=out, progress=progress)
    return float(np.median(times))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=N_FRAMES)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    video, generated_s = bench_video(args.frames)
    out: dict = {"video": str(video), "frames": args.frames, "generated_seconds": generated_s, "stages": {}}
    with tempfile.TemporaryDirectory(prefix="scenemark-pipeline-") as root:
        t = time.perf_counter()
        cache = build_cache(open_source(video), root)
        out["stages"]["decode_to_cache"] = time.perf_counter() - t
        n = cache.n_frames

        t = time.perf_counter()
        model = build_encoder(TrainConfig.paper(fps=FPS).encoder_config()).eval()
        z = embed_frames(model, cache.model_frames)
        out["stages"]["embed_paper_224"] = time.perf_counter() - t
        # The floor that proves what the embedding can reach here: work per frame / best rate.
        precision = resolve_precision(torch.device("cpu"), "auto")
        flops = encoder_flops(model, model.config.input_size)
        rate = matmul_gflops(precision)
        out["embed_floor"] = {"precision": precision, "gflop_per_frame": round(flops / 1e9, 3),
                              "matmul_gflops": round(rate, 1), "seconds": round(n * flops / 1e9 / rate, 1)}

        t = time.perf_counter()
        ds = ds_histograms(z, z)
        out["stages"]["ds"] = time.perf_counter() - t

        # Anchors every 10 s with cycling labels stand in for a driver's (speed does not depend on them).
        anchors = [Anchor(k, CODES[i % 3]) for i, k in enumerate(range(0, n, 10 * FPS))]
        t = time.perf_counter()
        ref = reference_labels(anchors, n, CODES)
        profiles = build_profiles(ds, {0: None, 1: None, 2: None}, ref)
        labels, _ = label_frames(ds, profiles)
        out["stages"]["scp_and_labels"] = time.perf_counter() - t

        anchor_frames = [a.frame for a in anchors]
        out["train_step_seconds"] = {
            p: step_seconds(p, cache.model_frames, anchor_frames) for p in ("fast", "paper")
        }
        cache.close()
    total = sum(out["stages"].values())
    out["total_seconds"] = total
    out["frames_per_second"] = {k: n / v for k, v in out["stages"].items()}
    out["target_seconds"] = TARGET_SECONDS
    out["meets_target"] = total <= TARGET_SECONDS
    out["cpu"] = cpu_description()  # figures from different boxes are never compared blind
    if not args.json:
        print(machine_line(out["cpu"]))
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"{n} frames of {video.name}" + (f" (generated in {generated_s:.0f} s)" if generated_s else ""))
        for k, v in out["stages"].items():
            print(f"  {k:<18} {v:8.1f} s  {n / v:9.0f} frames/s")
        print(f"  {'total':<18} {total:8.1f} s  target <= {TARGET_SECONDS:.0f} s: {'yes' if out['meets_target'] else 'NO'}")
        f = out["embed_floor"]
        print(f"  embedding floor ({f['precision']}): {f['gflop_per_frame']} GFLOP a frame x {n} frames / "
              f"{f['matmul_gflops']} GFLOP/s (a {f['precision']} matmul here) = {f['seconds']} s")
        for p, s in out["train_step_seconds"].items():
            print(f"  training step ({p}, 144 images): {s:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
