"""Time a training step of both presets and embedding throughput, on this machine, as medians.

    .venv/bin/python bench/train_step.py [--json] [--steps 5] [--compile]

Training: one real ``annotator.method.train.train_step`` (sample, crop/resize, jitter, encode 8 x 18
images, InfoNCE, fused Adam) for the paper preset (224 px) and the fast preset, each in its
configured precision and, as the baseline measured in the same process, in fp32.
Embedding: images/s at 224 and at the fast size in fp32 and bf16 autocast, with the smallest
cosine between the two precisions' embeddings of the same frames. ``--compile`` adds
torch.compile (inductor, frozen weights): compile seconds and the compiled throughput.
The transfer preset's frozen backbone (EfficientNet-Lite0, 224 px, pretrained): frames/s in fp32
and bf16 and the smallest cosine between them; "auto" picks bf16 only where it is fast.
Synthetic random frames and random weights: this measures speed, not quality.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from dataclasses import replace

import numpy as np
import torch

from annotator.method.embed import embed_frames
from annotator.method.model import build_encoder
from annotator.method.sampling import anchor_windows
from annotator.method.train import (
    TrainConfig,
    autocast_for,
    make_optimizer,
    resolve_device,
    resolve_precision,
    train_step,
)
from annotator.core.machine import cpu_description, machine_line


def synthetic_frames(n: int, size: int = 224, seed: int = 0) -> np.ndarray:
    """Random uint8 frames, the shape of the frame cache's model array."""
    return np.random.default_rng(seed).integers(0, 256, (n, size, size, 3), dtype=np.uint8)


def time_train_steps(config: TrainConfig, frames: np.ndarray, steps: int, device: torch.device) -> dict:
    """Median seconds of ``steps`` training steps after one warm-up step."""
    torch.manual_seed(0)
    model = build_encoder(config.encoder_config()).to(device).train()
    optimizer = make_optimizer(model, config)
    # Twelve windows over the frames; a step's cost depends on the images drawn, not on δ.
    spacing = max(2, len(frames) // 12)
    anchors = list(range(0, len(frames), spacing))
    plan = anchor_windows(anchors, len(frames), min(config.delta, spacing - 1))
    rng = np.random.default_rng(0)
    times = []
    for i in range(steps + 1):
        t = time.perf_counter()
        train_step(model, optimizer, frames, plan, config, rng, device)
        if device.type == "cuda":
            torch.cuda.synchronize()
        if i:  # the first step pays one-off allocations
            times.append(time.perf_counter() - t)
    return {"median_s": round(statistics.median(times), 4), "min_s": round(min(times), 4), "steps": steps}


def time_embedding(config: TrainConfig, frames: np.ndarray, device: torch.device, repeats: int,
                   compile_too: bool) -> dict:
    """Images/s embedding ``frames`` in fp32 and bf16 (median of ``repeats``), and their agreement."""
    torch.manual_seed(0)
    model = build_encoder(config.encoder_config()).to(device).eval()
    out: dict = {}
    z = {}
    for precision in ("fp32", "bf16"):
        embed_frames(model, frames[:64], batch_size=64, device=device, precision=precision, compile=False)  # warm-up
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            z[precision] = embed_frames(model, frames, batch_size=64, device=device, precision=precision,
                                        compile=False)
            times.append(time.perf_counter() - t)
        out[f"{precision}_img_per_s"] = round(len(frames) / statistics.median(times), 1)
    out["bf16_vs_fp32_min_cosine"] = round(float((z["fp32"] * z["bf16"]).sum(axis=1).min()), 5)
    out["bf16_speedup"] = round(out["bf16_img_per_s"] / out["fp32_img_per_s"], 2)
    if compile_too:
        t = time.perf_counter()
        embed_frames(model, frames[:64], batch_size=64, device=device, precision="bf16", compile=True)
        out["compile_s"] = round(time.perf_counter() - t, 1)
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            embed_frames(model, frames, batch_size=64, device=device, precision="bf16", compile=True)
            times.append(time.perf_counter() - t)
        out["bf16_compiled_img_per_s"] = round(len(frames) / statistics.median(times), 1)
    return out


def time_backbone(frames: np.ndarray, device: torch.device, repeats: int = 3) -> dict:
    """The transfer preset's frozen EfficientNet-Lite0 at 224 px: frames/s in fp32 and bf16 autocast,
    and how far bf16 features stray (min cosine to fp32)."""
    from annotator.method.backbone import backbone_features, load_backbone

    model = load_backbone(device)
    small = np.ascontiguousarray(frames)
    out, feats = {}, {}
    for precision in ("fp32", "bf16"):
        with autocast_for(device, precision):
            backbone_features(model, small[:8], device=device)  # warm-up
            times = []
            for _ in range(repeats):
                start = time.perf_counter()
                feats[precision] = backbone_features(model, small, device=device)
                times.append(time.perf_counter() - start)
        out[f"{precision}_img_per_s"] = round(len(small) / statistics.median(times), 1)
    a, b = feats["fp32"], feats["bf16"]
    cos = (a * b).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    out["bf16_speedup"] = round(out["bf16_img_per_s"] / out["fp32_img_per_s"], 2)
    out["bf16_vs_fp32_min_cosine"] = round(float(cos.min()), 4)
    out["auto_picks"] = resolve_precision(device, "auto")
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print a table (or JSON with --json)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--steps", type=int, default=5, help="timed training steps per setting")
    parser.add_argument("--embed-frames", type=int, default=256, help="frames per embedding run")
    parser.add_argument("--compile", action="store_true", help="also time torch.compile for embedding")
    parser.add_argument("--device", default=None, help="cpu or cuda (default: auto)")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch threads (default: every core, as training uses)")
    parser.add_argument("--preset", choices=("paper", "fast"), action="append",
                        help="only this preset (repeatable; default both)")
    args = parser.parse_args(argv)

    device = resolve_device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)  # a busy shared machine: see the report on oversubscription
    frames = synthetic_frames(max(args.embed_frames, 256))
    # The fast preset pairs by category, which needs labelled anchors; a step with the paper's
    # window pairing draws the same number of images of the same size, so it times the same.
    presets = {"paper": TrainConfig.paper(), "fast": TrainConfig.fast(pairing="window")}
    presets = {k: v for k, v in presets.items() if not args.preset or k in args.preset}
    report: dict = {"device": str(device), "threads": torch.get_num_threads(), "cpu_count": os.cpu_count(),
                    "load_avg_1min": round(os.getloadavg()[0], 2), "train_step": {}, "embed": {}}
    for name, config in presets.items():
        precision = resolve_precision(device, config.precision)
        row = {"input": config.input_size, "precision": precision,
               "configured": time_train_steps(config, frames, args.steps, device)}
        if precision != "fp32":
            row["fp32"] = time_train_steps(replace(config, precision="fp32"), frames, max(2, args.steps // 2), device)
            row["speedup_vs_fp32"] = round(row["fp32"]["median_s"] / row["configured"]["median_s"], 2)
        report["train_step"][name] = row
        report["embed"][f"{name}_{config.input_size}"] = time_embedding(
            config, frames[: args.embed_frames], device, repeats=3, compile_too=args.compile)
    report["backbone_lite0_224"] = time_backbone(synthetic_frames(64), device)
    report["cpu"] = cpu_description()  # figures from different boxes are never compared blind
    if not args.json:
        print(machine_line(report["cpu"]))
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"device {report['device']}, {report['threads']} threads, load {report['load_avg_1min']}")
    for name, row in report["train_step"].items():
        extra = f"  fp32 {row['fp32']['median_s']:.3f} s  ({row['speedup_vs_fp32']}x)" if "fp32" in row else ""
        print(f"train step {name:5s} {row['input']:3d}px {row['precision']}: {row['configured']['median_s']:.3f} s{extra}")
    for name, row in report["embed"].items():
        compiled = (f"  compiled {row['bf16_compiled_img_per_s']:.0f} img/s (compile {row['compile_s']} s)"
                    if "compile_s" in row else "")
        print(f"embed {name:10s}: fp32 {row['fp32_img_per_s']:.0f} img/s  bf16 {row['bf16_img_per_s']:.0f} img/s "
              f"({row['bf16_speedup']}x, min cosine {row['bf16_vs_fp32_min_cosine']}){compiled}")
    b = report["backbone_lite0_224"]
    print(f"transfer backbone (EfficientNet-Lite0, 224 px): fp32 {b['fp32_img_per_s']:.0f} img/s  bf16 {b['bf16_img_per_s']:.0f} "
          f"img/s ({b['bf16_speedup']}x, min cosine {b['bf16_vs_fp32_min_cosine']}); auto picks {b['auto_picks']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
