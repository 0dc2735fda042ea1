"""Embed every frame of a video with a trained encoder, in bounded memory.

Frames are read from the frame cache (an (N, H, W, 3) uint8 array, usually a memmap) one batch at
a time, so memory stays at one batch of pixels plus the (N, D) float32 output. Eval mode,
inference_mode, bf16 autocast where it is fast (a trained fast-preset model on the MetaDrive drive:
min cosine 0.99997 to fp32, pairwise similarities within 0.0064; bench/train_step.py re-measures
on random weights).

torch.compile (inductor, frozen weights), measured on this 2-core CPU with one thread, bf16: at
224 px 380 -> 780 img/s for a 15.5 s cold compile; at 112 px 2,100 -> 2,500 img/s (not worth
it). So ``compile=None`` (auto) compiles only on the CPU, at >= 160 px, for >= 10,000 frames
(where the saving exceeds the compile time), and falls back to eager if compiling fails (e.g. no
C++ compiler).

``mirror_average`` embeds each frame and its left-right mirror and takes the normalised sum
(test-time augmentation). For an encoder trained with mirrors (the fast preset flips half its
images) both views are in-distribution, and the average removes what the side of the road
contributes; on the demo drives it raised nearest-centroid accuracy on the new drive by 0.7-2
points (docs/method.md section 5). It doubles the encoder work.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..core.atomic import write_atomically
from .model import FrameEncoder, build_encoder, resize_frames
from .train import autocast_for, config_from_dict, read_checkpoint, resolve_device, resolve_precision

log = logging.getLogger(__name__)

EmbedProgressFn = Callable[[int, int], None]  # (frames done, total)
COMPILE_MIN_FRAMES = 10_000  # below this the cold compile costs more than it saves
COMPILE_MIN_INPUT = 160  # at 112 px compiled inference was only 1.2x faster


def load_model(checkpoint_path: str | os.PathLike, device: str | torch.device | None = None) -> FrameEncoder:
    """The encoder stored in a training checkpoint, in eval mode, on ``device`` (default: auto)."""
    ckpt = read_checkpoint(checkpoint_path)
    return encoder_from_weights({"config": ckpt["config"], "model": ckpt["model"]}, device)


def encoder_weights(checkpoint_path: str | os.PathLike) -> dict:
    """What ``encoder_from_weights`` needs of a training checkpoint: its config and the model's
    state, without the optimiser's (a third of the file): what travels to another machine."""
    ckpt = read_checkpoint(checkpoint_path)
    return {"config": ckpt["config"], "model": ckpt["model"]}


def encoder_from_weights(weights: dict, device: str | torch.device | None = None) -> FrameEncoder:
    """The encoder of ``encoder_weights``' dict, in eval mode, on ``device`` (default: auto)."""
    model = build_encoder(config_from_dict(weights["config"]).encoder_config())
    model.load_state_dict(weights["model"])
    return model.to(resolve_device(device)).eval()


def embed_frames(
    model: FrameEncoder,
    frames: np.ndarray,
    batch_size: int = 64,
    device: str | torch.device | None = None,
    progress: EmbedProgressFn | None = None,
    *,
    precision: str = "auto",
    compile: bool | None = None,
    mirror_average: bool = False,
) -> np.ndarray:
    """(N, H, W, 3) uint8 frames -> (N, D) float32 unit vectors, ``batch_size`` frames at a time.

    ``precision``: "auto" (bf16 where fast), "bf16" or "fp32". ``compile``: True/False, or None
    for the measured policy in the module docstring. A compiled model sees a padded last batch,
    so it compiles once. ``mirror_average``: see the module docstring.
    """
    if not isinstance(frames, np.ndarray) or frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        shape = getattr(frames, "shape", None)
        raise ValueError(f"frames must be a (N, H, W, 3) uint8 array, got {type(frames).__name__} of shape {shape}")
    if int(batch_size) != batch_size or batch_size < 1:
        raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
    device = resolve_device(device)
    precision = resolve_precision(device, precision)
    model = model.to(device).eval()
    n, size = int(frames.shape[0]), model.config.input_size
    auto = compile is None
    if auto:
        compile = device.type == "cpu" and size >= COMPILE_MIN_INPUT and n >= COMPILE_MIN_FRAMES
    forward: Callable[[torch.Tensor], torch.Tensor] = model
    if compile:
        # freezing: weights become constants, so inductor folds and prepacks them (the 2x here).
        forward = torch.compile(model, options={"freezing": True})
    out = np.empty((n, model.config.output_dim), dtype=np.float32)
    with torch.inference_mode(), autocast_for(device, precision):
        for start in range(0, n, batch_size):
            # One batch off the memmap, resized on the CPU exactly as in training (crop off).
            chunk = resize_frames(np.asarray(frames[start : start + batch_size]), size)
            if not chunk.flags.writeable:
                chunk = chunk.copy()  # torch.from_numpy wants writable memory; a read-only memmap is not
            count = chunk.shape[0]
            if compile and count < batch_size:
                chunk = np.concatenate([chunk, np.zeros((batch_size - count, *chunk.shape[1:]), np.uint8)])
            x = model.preprocess(torch.from_numpy(chunk).to(device))
            try:
                z = forward(x)
            except Exception as exc:  # only the auto policy forgives a failed compile
                if not (auto and compile and start == 0):
                    raise
                log.warning("torch.compile failed (%s); embedding without it", exc)
                forward, compile = model, False
                z = forward(x)
            if mirror_average:
                z = mirror_averaged(z, forward(x.flip(-1)))
            out[start : start + count] = z[:count].float().cpu().numpy()
            if progress is not None:
                progress(start + count, n)
    return out


def mirror_averaged(z: torch.Tensor, z_mirror: torch.Tensor) -> torch.Tensor:
    """The unit-length sum of a frame's embedding and its mirror image's, in float32."""
    total = z.float() + z_mirror.float()
    return total / total.norm(dim=1, keepdim=True).clamp_min(1e-12)


def save_embeddings(path: str | os.PathLike, z: np.ndarray) -> Path:
    """Write (N, D) embeddings as float32 .npy atomically (temp file in the same folder, os.replace)."""
    z = np.asarray(z)
    if z.ndim != 2:
        raise ValueError(f"embeddings must be a 2-D (N, D) array, got shape {z.shape}")
    path = Path(path)
    if path.suffix != ".npy":
        raise ValueError(f"embeddings path must end in .npy, got {str(path)!r}")
    return write_atomically(path, lambda f: np.save(f, z.astype(np.float32, copy=False)))
