"""Online prediction speed: frames labelled one at a time as they are decoded, for every preset.

    python bench/online.py [--frames 300] [--train-frames 5400] [--json]

The encoder's weights do not change its speed, so each preset's encoder is freshly initialised;
its SCPs, class centroids and training embeddings are random (unit vectors of a 3-minute 30 fps
training video). Each preset labels as its runs do (server.runs.pipeline.profile_config_for): ``paper``
by DS/SCP per frame; ``fast`` by the nearest centroid on mirror-averaged embeddings of its
three-member ensemble (each member encodes the frame and its mirror), smoothed over 2 s, so its
labels come a second late; ``transfer`` as a stream (annotator.method.transfer_stream: the
backbone on every third frame, the odometry, nearest centroid, 2 s smoothing and the gate), with a
random fitted space and centroids, so its labels come its ``latency_frames`` late. Decodes the
720p long-GOP bench video (bench/frames.py makes it) and reports sustained frames/s and per-frame
latency (resize + embed + scores + argmin; for transfer whatever the frame's push did), p50 and p95.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]

from annotator.method.labelling import smoothing_window
from annotator.method.model import build_encoder
from annotator.method.backbone import FEATURE_DIM
from annotator.method.features import FeatureSpace
from annotator.method.online import OnlineLabeler, file_model_frames, file_stream_frames, label_stream, summarize
from annotator.method.transfer import TransferConfig, TransferModel
from annotator.method.transfer_stream import TransferLabeler
from annotator.method.train import TrainConfig
from server.runs.pipeline import profile_config_for
from annotator.core.machine import cpu_description, machine_line

BINS, CATEGORIES = 50, 3


def transfer_speed(video: Path, frames: int, ahead_weight: float | None = None) -> dict:
    """A transfer run's stream over ``frames`` frames of ``video``, fitted space and centroids random;
    ``ahead_weight`` (default: the config's) > 0: one that also looks at the lane ahead (two backbone
    passes a looked-at frame), 0: the frame alone."""
    rng = np.random.default_rng(0)
    config = TransferConfig() if ahead_weight is None else TransferConfig(ahead_weight=ahead_weight)
    views = 2 if config.ahead_weight > 0 else 1
    width, components = views * FEATURE_DIM, views * config.components
    space = FeatureSpace(rng.normal(size=(width, components)) / np.sqrt(width), config.motion_weight)
    centroids = rng.normal(size=(CATEGORIES, space.dim))
    centroids /= np.linalg.norm(centroids, axis=1, keepdims=True)
    labeler = TransferLabeler(TransferModel(config, space), centroids, ("SR", "TR", "AT"))
    window = smoothing_window(profile_config_for("transfer").smooth_seconds, 30.0)
    list(label_stream(labeler.stream(30.0, window), itertools.islice(file_stream_frames(str(video)), 10)))  # warm-up
    stream = labeler.stream(30.0, window)
    t = time.perf_counter()
    results = list(label_stream(stream, itertools.islice(file_stream_frames(str(video)), frames)))
    s = summarize(results, time.perf_counter() - t)
    return {"input": 224, "members": 0, "rule": "centroid, gated", "mirror_average": False, "stride": stream.stride,
            "smoothing_frames": window, "late_frames": stream.latency_frames, "fps": round(s.fps, 1),
            "label_ms_p50": round(s.label_ms_p50, 1), "label_ms_p95": round(s.label_ms_p95, 1),
            "decode_wait_ms_p50": round(s.wait_ms_p50, 2)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--train-frames", type=int, default=5400)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    import frames as bench_frames  # the 720p long-GOP video of bench/frames.py

    video, _ = bench_frames.bench_video(60, 30, 250)  # made once, then reused from bench/out/
    out = {"video": str(video.name), "frames": args.frames, "train_frames": args.train_frames,
           "threads": torch.get_num_threads(), "load_avg": round(os.getloadavg()[0], 2), "presets": {}}
    for name, config in (("fast", TrainConfig.fast()), ("paper", TrainConfig.paper())):
        rng = np.random.default_rng(0)
        dim = config.encoder_config().output_dim  # 128, or 384 for the fast preset's three members
        train_z = rng.normal(size=(args.train_frames, dim)).astype(np.float32)
        train_z /= np.linalg.norm(train_z, axis=1, keepdims=True)
        profiles = rng.dirichlet(np.ones(BINS), size=CATEGORIES)
        centroids = rng.normal(size=(CATEGORIES, dim))
        centroids /= np.linalg.norm(centroids, axis=1, keepdims=True)
        torch.manual_seed(0)
        model = build_encoder(config.encoder_config()).eval()
        profile = profile_config_for(name)
        labeler = OnlineLabeler(model, train_z, profiles, BINS, rule=profile.rule, centroids=centroids,
                                mirror_average=profile.mirror_average)
        window = smoothing_window(profile.smooth_seconds, 30.0)
        list(label_stream(labeler, itertools.islice(file_model_frames(str(video)), 5)))  # warm-up
        t = time.perf_counter()
        results = list(label_stream(labeler, itertools.islice(file_model_frames(str(video)), args.frames), window))
        s = summarize(results, time.perf_counter() - t)
        out["presets"][name] = {"input": config.input_size, "members": config.members, "rule": profile.rule, "mirror_average": profile.mirror_average,
                                "smoothing_frames": window, "late_frames": window // 2, "fps": round(s.fps, 1), "label_ms_p50": round(s.label_ms_p50, 1),
                                "label_ms_p95": round(s.label_ms_p95, 1), "decode_wait_ms_p50": round(s.wait_ms_p50, 2)}
    out["presets"]["transfer"] = transfer_speed(video, args.frames)  # the default: the frame and the lane ahead
    out["presets"]["transfer, ahead_weight=0"] = transfer_speed(video, args.frames, ahead_weight=0.0)
    out["cpu"] = cpu_description()  # figures from different boxes are never compared blind
    if not args.json:
        print(machine_line(out["cpu"]))
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"online labelling of {args.frames} frames of {video.name} against {args.train_frames} training frames "
              f"({out['threads']} threads, load {out['load_avg']})")
        for name, r in out["presets"].items():
            print(f"  {name:8s} {r['input']}px, {r['rule']}{' mirror-averaged' if r['mirror_average'] else ''}: "
                  f"{r['fps']} frames/s sustained; latency p50 {r['label_ms_p50']} ms, p95 {r['label_ms_p95']} ms; "
                  f"decode wait p50 {r['decode_wait_ms_p50']} ms; labels {r['late_frames']} frames late")
    return 0


if __name__ == "__main__":
    sys.exit(main())
