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

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

from annotator.core.anchors import Anchor, reference_labels
from annotator.media.framecache import build_cache
from annotator.media.video import open_source
from annotator.media.videowrite import write_h264
from annotator.method.ds import ds_histograms
from annotator.method.embed import embed_frames
from annotator.method.labelling import build_profiles, label_frames
from annotator.method.model import build_encoder
from annotator.method.train import TrainConfig, train
from annotator.core.machine import cpu_description, machine_line

# The 720p test-pattern drive of bench/frames.py (textured scroll, lane dashes, a car, sensor noise).
_spec = importlib.util.spec_from_file_location("bench_frames", ROOT / "bench" / "frames.py")
bench_frames = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench_frames)

FPS = 30
N_FRAMES = 36_924  # the paper's video
TARGET_SECONDS = 240.0
CODES = ["SR", "TR", "AT"]


def bench_video(n_frames: int) -> tuple[Path, float | None]:
    path = bench_frames.OUT_DIR / f"pipeline_720p_{n_frames}f_{FPS}fps_gop250_v1.mp4"
    if path.is_file():
        return path, None
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".partial.mp4")
    t = time.perf_counter()
    write_h264(tmp, bench_frames.drive_frames(n_frames), FPS, gop=250, preset="superfast", crf=26)
    os.replace(tmp, path)
    return path, time.perf_counter() - t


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
        for p, s in out["train_step_seconds"].items():
            print(f"  training step ({p}, 144 images): {s:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
