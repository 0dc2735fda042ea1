"""Train the scene encoder from anchors (paper Sec. III-C), readable top to bottom.

One step: sample B queries with a positive and n negatives each from the anchor windows
(``annotator.method.sampling``), load those frames from the (memmapped) frame cache, resize to the
preset's input, augment, encode, InfoNCE (eq. 1), Adam. Labels never enter the loss; with
``pairing="category"`` (beyond the paper, the fast preset) they choose which windows pair. An
ensemble (``members`` > 1, the fast preset) encodes the same batch with every member and averages
the members' losses; ``negatives="batch"`` (an option, off in both presets) draws (query, q+) pairs
only and takes the batch's other-label images as negatives.

Augmentation (each image independently):
- random resized crop covering 85-100 % of the area, square (the cached frames are already
  squashed to a square; an aspect jitter would bend road geometry, which is what a turn looks like);
- brightness and contrast jitter of +-10 % (lighting changes along a drive, meaning does not);
- optional hue, saturation, grayscale, blur and horizontal flip (``annotator.method.augment``; off by
  default, the fast preset flips half the images: a mirrored turn is still a turn).

An *epoch* is ceil(total window frames / B) steps: as many queries as the windows hold frames.
A checkpoint (model, optimiser, step, losses, every RNG state, config, the anchors and their
labels) is written atomically at the end of every epoch, when cancelled, and at the end; resuming
from it continues the same run exactly (bit for bit on CPU in fp32).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np
import torch

from ..core.anchors import Anchor
from ..core.atomic import write_atomically
from ..core.errors import UserError
from ..core.machine import bf16_allowed_by_isa_cap
from .augment import Augmentation, augment_images
from .model import (
    DEFAULT_TAU,
    EncoderConfig,
    FrameEncoder,
    batch_info_nce_loss,
    build_encoder,
    info_nce_loss,
    load_pretrained,
    resize_frames,
)
from .sampling import (
    DEFAULT_GUARD_SECONDS,
    DEFAULT_NEGATIVES,
    PAIRINGS,
    WindowPlan,
    anchor_windows,
    default_delta,
    sample_by_category,
    sample_from_plan,
    sample_pairs_by_category,
    video_windows,
)

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "scenemark.encoder-checkpoint"
CHECKPOINT_VERSION = 1
CHECKPOINT_NAME = "checkpoint.pt"
PRECISIONS = ("auto", "bf16", "fp32")
LR_SCHEDULES = ("constant", "cosine")
NEGATIVES = ("own", "batch")
CPU_THREADS_ENV = "SCENEMARK_CPU_THREADS"
FAST_WINDOW_SECONDS = 10.0  # longer than any segment: the fast preset's windows run to the next anchor

ProgressFn = Callable[[int, int, float, float], None]  # (step, total, loss, eta_s)


class CheckpointError(UserError):
    """A checkpoint that is not ours, or does not belong to this run."""


class TrainConfigError(UserError):
    """A training setting out of range (a TrainConfig field such as --steps or --seed, or SCENEMARK_CPU_THREADS)."""


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a training run (stored in every checkpoint)."""

    input_size: int = 224
    embed_dim: int = 128
    width: float = 1.0
    head_hidden: int = 4096
    members: int = 1  # > 1: an ensemble of independently initialised encoders (model.EncoderEnsemble)
    delta: int = 15  # window [k_i, k_i + delta] in frames; presets derive it from fps
    batch_queries: int = 8
    n_negatives: int = DEFAULT_NEGATIVES
    tau: float = DEFAULT_TAU
    lr: float = 1e-4
    lr_schedule: str = "constant"  # or "cosine": lr * (1 + cos(pi * step / steps)) / 2, down to 0 at the end
    weight_decay: float = 0.0
    steps: int = 2000
    seed: int = 0
    precision: str = "auto"  # bf16 autocast where fast (3.6x on an AMX CPU), else fp32; or force one
    crop_scale_min: float = 0.85  # random resized crop keeps this fraction of the area at least
    jitter: float = 0.1  # brightness and contrast factors in [1 - jitter, 1 + jitter]
    # Extra augmentation (annotator.method.augment); the defaults switch it off, as in the first runs.
    hue: float = 0.0  # largest hue shift, degrees
    saturation: float = 0.0  # saturation factor in [1 - s, 1 + s]
    grayscale: float = 0.0  # probability of a gray image
    blur: float = 0.0  # probability of a Gaussian blur, sigma uniform in [0.1, blur_sigma] px
    blur_sigma: float = 1.5
    flip: float = 0.0  # probability of a horizontal mirror (a left turn stays a turn)
    guard: int = 0  # frames left out of a window before the next anchor (the driver marks late)
    # "window": the paper's pairs (q+ from the own window, negatives from the neighbours');
    # "category" (beyond the paper): q+ from another anchor of the same label, negatives from other labels.
    pairing: str = "window"
    # "own": each query its n_negatives dedicated negatives (eq. 1); "batch" (beyond the paper, needs
    # category pairing): batch_queries (query, q+) pairs, every image of another label a negative.
    negatives: str = "own"
    pretrained_path: str | None = None  # torchvision alexnet state dict (features.*), local file

    def __post_init__(self) -> None:
        self.encoder_config()  # validates the encoder fields
        self.augmentation()  # validates the augmentation fields
        for name in ("delta", "batch_queries", "n_negatives", "steps", "seed", "guard"):
            value = getattr(self, name)
            lowest = 0 if name in ("delta", "seed", "guard") else 1
            if int(value) != value or value < lowest:
                raise TrainConfigError(f"TrainConfig.{name} must be an integer >= {lowest}, got {value!r}")
        if not self.tau > 0:
            raise TrainConfigError(f"TrainConfig.tau must be > 0, got {self.tau!r}")
        if not self.lr > 0 or self.weight_decay < 0:
            raise TrainConfigError(f"TrainConfig.lr must be > 0 and weight_decay >= 0, got {self.lr!r}, {self.weight_decay!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise TrainConfigError(f"TrainConfig.lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        if self.pairing not in PAIRINGS:
            raise TrainConfigError(f"TrainConfig.pairing must be one of {PAIRINGS}, got {self.pairing!r}")
        if self.negatives not in NEGATIVES:
            raise TrainConfigError(f"TrainConfig.negatives must be one of {NEGATIVES}, got {self.negatives!r}")
        if self.negatives == "batch" and self.pairing != "category":
            raise TrainConfigError('TrainConfig.negatives "batch" needs pairing "category" (negatives are the other labels)')
        if self.precision not in PRECISIONS:
            raise TrainConfigError(f"TrainConfig.precision must be one of {PRECISIONS}, got {self.precision!r}")
        if not 0 < self.crop_scale_min <= 1 or not 0 <= self.jitter < 1:
            raise TrainConfigError(
                f"TrainConfig.crop_scale_min must be in (0, 1] and jitter in [0, 1), "
                f"got {self.crop_scale_min!r}, {self.jitter!r}"
            )

    def encoder_config(self) -> EncoderConfig:
        """The encoder shape this run trains."""
        return EncoderConfig(self.input_size, self.embed_dim, self.width, self.head_hidden, self.members)

    def augmentation(self) -> Augmentation:
        """The extra augmentations this run applies after the crop (before brightness/contrast)."""
        return Augmentation(self.hue, self.saturation, self.grayscale, self.blur, self.blur_sigma, self.flip)

    @classmethod
    def paper(cls, fps: float = 30.0, **overrides) -> "TrainConfig":
        """The paper's setting: AlexNet at 224x224, fc 9216-4096-128, n = 16, delta = 0.5 s."""
        return replace(cls(delta=default_delta(fps)), **overrides)

    @classmethod
    def fast(cls, fps: float = 30.0, **overrides) -> "TrainConfig":
        """A CPU-friendly run: 112 px, an ensemble of 3 half-width AlexNets with 512-wide heads, 800 steps.

        Unlike ``paper`` it trains on whole segments with category pairing (beyond the paper):
        delta = FAST_WINDOW_SECONDS (each window runs to the next anchor), a guard of
        DEFAULT_GUARD_SECONDS before the next anchor, q+ from another anchor of the same label,
        horizontal flips, and the lr on a cosine from 1e-4 down to 0. Why each choice, with the
        measurements: docs/method.md sections 2 (sampling), 3 (lr), 5b (cosine) and 5c (ensemble).
        """
        base = cls(input_size=112, head_hidden=512, steps=800, delta=default_delta(fps, FAST_WINDOW_SECONDS),
                   guard=default_delta(fps, DEFAULT_GUARD_SECONDS), pairing="category", flip=0.5,
                   lr_schedule="cosine", members=3, width=0.5)
        return replace(base, **overrides)


@dataclass
class TrainResult:
    """What a call to :func:`train` did; ``losses`` covers the whole run, resumed parts included."""

    checkpoint_path: Path
    losses: list[float]
    steps: int
    seconds: float
    cancelled: bool
    notes: list[str] = field(default_factory=list)  # window clipping, from the sampler


def resolve_device(device: str | torch.device | None) -> torch.device:
    """``None`` -> CUDA when available, else CPU using every core (torch.set_num_threads).

    Every core is right on a machine of one's own. On a shared, busy 2-core machine one thread was
    up to 9x faster for bf16 (another process at 200 % CPU: 0.37 s vs 3.4 s a fast-preset step):
    there the environment variable SCENEMARK_CPU_THREADS (a positive integer) sets the thread count.
    """
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(device)
    if device.type == "cpu":
        torch.set_num_threads(cpu_threads())
    return device


def cpu_threads() -> int:
    """SCENEMARK_CPU_THREADS when set, else every core."""
    raw = os.environ.get(CPU_THREADS_ENV, "").strip()
    if not raw:
        return os.cpu_count() or 1
    if not raw.isdigit() or int(raw) < 1:
        raise TrainConfigError(f"{CPU_THREADS_ENV}={raw!r}: expected a positive integer number of threads")
    return int(raw)


def bf16_is_fast(device: torch.device) -> bool:
    """CUDA, or a CPU with AMX or AVX512-BF16 (elsewhere bf16 autocast is emulated and slower) that
    ``ONEDNN_MAX_CPU_ISA`` does not cap below them (see annotator.core.machine)."""
    if device.type == "cuda":
        return True
    if device.type != "cpu" or not bf16_allowed_by_isa_cap():
        return False
    checks = [getattr(torch.cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")]
    return any(check is not None and check() for check in checks)


def amx_is_usable(device: torch.device) -> bool:
    """A CPU ``device`` with AMX tiles that ``ONEDNN_MAX_CPU_ISA`` does not cap: where the fast
    preset's 800 steps train in minutes without a GPU (222 s on a 2-core AMX Xeon, against 20-24
    minutes in fp32 on 2-core CPUs without it; docs/method.md section 7)."""
    check = getattr(torch.cpu, "_is_amx_tile_supported", None)
    return device.type == "cpu" and bf16_allowed_by_isa_cap() and check is not None and bool(check())


def resolve_precision(device: torch.device, precision: str) -> str:
    """"auto" -> "bf16" where :func:`bf16_is_fast`, else "fp32"; "bf16"/"fp32" unchanged."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "auto":
        return "bf16" if bf16_is_fast(device) else "fp32"
    return precision


def autocast_for(device: torch.device, precision: str) -> contextlib.AbstractContextManager:
    """bf16 autocast on ``device`` for precision "bf16" (or "auto" where fast), nothing for "fp32"."""
    if resolve_precision(device, precision) == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def crop_and_resize(frames: np.ndarray, size: int, crop_scale_min: float, rng: np.random.Generator) -> np.ndarray:
    """uint8 (M, H, W, 3) -> (M, size, size, 3): a random crop of each frame, resized (cv2).

    Each crop keeps the frame's aspect and a uniform [crop_scale_min, 1] fraction of its area, at
    a uniform position. With crop_scale_min = 1 this is exactly :func:`resize_frames` (the
    embedding path), so a model sees the same pixels in training and labelling.
    """
    if crop_scale_min >= 1:
        return resize_frames(frames, size)
    m, h, w = frames.shape[:3]
    side = np.sqrt(rng.uniform(crop_scale_min, 1.0, m))
    crop_h = np.maximum(1, np.round(side * h)).astype(np.int64)
    crop_w = np.maximum(1, np.round(side * w)).astype(np.int64)
    top = (rng.random(m) * (h - crop_h + 1)).astype(np.int64)
    left = (rng.random(m) * (w - crop_w + 1)).astype(np.int64)
    out = np.empty((m, size, size, 3), dtype=np.uint8)
    for i in range(m):
        crop = frames[i, top[i] : top[i] + crop_h[i], left[i] : left[i] + crop_w[i]]
        shrink = crop_h[i] > size or crop_w[i] > size
        cv2.resize(crop, (size, size), dst=out[i], interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return out


class ConcatenatedFrames:
    """Several videos' (N_i, H, W, 3) uint8 frames (arrays or memmaps) read as one sequence, frame
    ``sum(N_0..N_{v-1}) + t`` being video v's frame t, without copying them: ``frames[idx]`` for an
    integer array gathers from each video. What ``train_on_videos`` samples batches from."""

    def __init__(self, parts: Sequence[np.ndarray]) -> None:
        if not parts:
            raise ValueError("ConcatenatedFrames needs one video at least")
        shapes = {tuple(p.shape[1:]) for p in parts}
        if len(shapes) != 1 or any(p.dtype != np.uint8 or p.ndim != 4 for p in parts):
            raise ValueError(f"every video's frames must be (N, H, W, 3) uint8 of one size, got {sorted(shapes)}")
        self.parts = list(parts)
        self.starts = np.cumsum([0] + [int(p.shape[0]) for p in parts])
        self.shape = (int(self.starts[-1]), *shapes.pop())
        self.dtype = np.dtype(np.uint8)

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, idx) -> np.ndarray:
        idx = np.asarray(idx, dtype=np.int64)
        if idx.ndim != 1:
            raise IndexError("ConcatenatedFrames takes a flat integer array of frame numbers")
        if idx.size and (idx.min() < 0 or idx.max() >= self.shape[0]):
            raise IndexError(f"frame numbers must lie in 0..{self.shape[0] - 1}")
        out = np.empty((idx.size, *self.shape[1:]), np.uint8)
        video = np.searchsorted(self.starts, idx, side="right") - 1
        for v in np.unique(video).tolist():
            rows = np.flatnonzero(video == v)
            out[rows] = self.parts[v][idx[rows] - self.starts[v]]
        return out


def load_batch(
    frames: np.ndarray | ConcatenatedFrames, idx: np.ndarray, model: FrameEncoder, config: TrainConfig,
    rng: np.random.Generator, device: torch.device,
) -> torch.Tensor:
    """Frames ``idx`` (any shape, flattened) -> augmented, normalised channels_last input on ``device``.

    Crop and resize on the CPU in uint8 (cv2: ~15-60 ms for 144 frames, where torch's grid_sample
    took ~450 ms at 224), then brightness b and contrast c folded into the normalisation:
    contrast about the image mean m, c * (b x - b m) + b m = (b c) x + b m (1 - c).
    """
    pixels = crop_and_resize(frames[idx.reshape(-1)], config.input_size, config.crop_scale_min, rng)
    aug = config.augmentation()
    if aug.active:
        if not (pixels.flags.owndata and pixels.flags.writeable):
            pixels = np.array(pixels)  # augment in place only on memory of our own
        augment_images(pixels, aug, rng)
    x = torch.from_numpy(pixels).to(device).permute(0, 3, 1, 2)  # channels_last view
    if config.jitter == 0:
        return model.normalize_uint8(x)
    m = pixels.shape[0]
    brightness = torch.from_numpy(rng.uniform(1 - config.jitter, 1 + config.jitter, m)).float()
    contrast = torch.from_numpy(rng.uniform(1 - config.jitter, 1 + config.jitter, m)).float()
    mean = x.mean(dim=(1, 2, 3), dtype=torch.float32).cpu() / 255.0
    return model.normalize_uint8(x, gain=brightness * contrast, offset=brightness * mean * (1 - contrast))


def train_step(
    model: FrameEncoder, optimizer: torch.optim.Optimizer, frames: np.ndarray, plan: WindowPlan,
    config: TrainConfig, rng: np.random.Generator, device: torch.device,
    window_labels: Sequence[int] | None = None,
) -> float:
    """One optimisation step on a freshly sampled batch; returns its InfoNCE loss.

    ``window_labels`` (one per window) are needed, and used, only with ``config.pairing == "category"``.
    """
    b, n = config.batch_queries, config.n_negatives
    if config.pairing == "category" and window_labels is None:
        raise ValueError('TrainConfig.pairing "category" needs the anchors\' labels (pass Anchor objects)')
    if config.negatives == "batch":
        idx, labels = sample_pairs_by_category(plan, window_labels, b, rng)  # (B, 2): query, positive
        x = load_batch(frames, idx.T, model, config, rng, device)  # queries first, then positives
        labels_t = torch.from_numpy(labels).to(device)
        with autocast_for(device, config.precision):
            z = model.member_embeddings(x).view(-1, 2, b, config.embed_dim)  # (members, 2, B, D)
        # Each member its own loss, averaged: Adam's steps do not depend on the 1/members scale.
        loss = torch.stack([batch_info_nce_loss(m[0], m[1], labels_t, config.tau) for m in z]).mean()
    else:
        if config.pairing == "category":
            idx = sample_by_category(plan, window_labels, b, n, rng)  # (B, 2 + n): query, positive, negatives
        else:
            idx = sample_from_plan(plan, b, n, rng)
        x = load_batch(frames, idx, model, config, rng, device)
        with autocast_for(device, config.precision):
            z = model.member_embeddings(x).view(-1, b, 2 + n, config.embed_dim)  # (members, B, 2 + n, D)
        loss = torch.stack([info_nce_loss(m[:, 0], m[:, 1], m[:, 2:], config.tau) for m in z]).mean()
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return float(loss.item())


def learning_rate(config: TrainConfig, step: int) -> float:
    """The learning rate of step ``step`` (0-based) under ``config.lr_schedule``."""
    if config.lr_schedule == "cosine":
        return config.lr * 0.5 * (1.0 + math.cos(math.pi * step / config.steps))
    return config.lr


def make_optimizer(model: FrameEncoder, config: TrainConfig) -> torch.optim.Adam:
    """Adam with the fused kernel (performance.md: it cut the CPU optimiser step from 225 to 45 ms at 224 px)."""
    return torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay, fused=True)


def save_checkpoint(path: Path, payload: dict) -> Path:
    """torch.save to a temporary file in the same folder, fsync, then os.replace (atomic)."""
    return write_atomically(path, lambda f: torch.save(payload, f))


def read_checkpoint(path: str | os.PathLike) -> dict:
    """Load a checkpoint written by :func:`train` (onto the CPU), checking its format."""
    return read_versioned(path, CHECKPOINT_FORMAT, CHECKPOINT_VERSION, "encoder", CheckpointError)


def read_versioned(path: str | os.PathLike, fmt: str, version: int | tuple[int, ...], what: str,
                   error: type[Exception]) -> dict:
    """A torch.save'd dict (onto the CPU, weights only) whose "format" is ``fmt`` and "version"
    ``version`` (or one of them); ``error`` naming the file otherwise."""
    if not os.path.isfile(path):
        raise error(f"checkpoint {str(path)!r} does not exist")
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(ckpt, dict) or ckpt.get("format") != fmt:
        raise error(f"{str(path)!r} is not a scenemark {what} checkpoint")
    versions = version if isinstance(version, tuple) else (version,)
    if ckpt.get("version") not in versions:
        names = [str(v) for v in versions]
        expected = names[0] if len(names) == 1 else ", ".join(names[:-1]) + " or " + names[-1]
        raise error(f"{str(path)!r} has {what} checkpoint version {ckpt.get('version')!r}, expected {expected}")
    return ckpt


def config_from_dict(d: dict) -> TrainConfig:
    """The TrainConfig stored in a checkpoint (unknown keys are an error: a newer format)."""
    known = {f.name for f in fields(TrainConfig)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise CheckpointError(f"checkpoint config has unknown fields {unknown}")
    return TrainConfig(**d)


def _check_resume(ckpt: dict, config: TrainConfig, anchors: list[int], n_frames: int) -> None:
    saved = config_from_dict(ckpt["config"])
    differ = [f.name for f in fields(TrainConfig)
              if f.name != "steps" and getattr(saved, f.name) != getattr(config, f.name)]
    if differ:
        raise CheckpointError(f"cannot resume: config differs from the checkpoint's in {differ} (only steps may change)")
    if ckpt["anchors"] != anchors or ckpt["n_frames"] != n_frames:
        raise CheckpointError("cannot resume: the checkpoint was trained on other anchors or another frame count")


def _anchor_frames(anchors: Sequence[int | Anchor]) -> list[int]:
    return sorted(int(a.frame) if isinstance(a, Anchor) else int(a) for a in anchors)


def _window_labels(anchors: Sequence[int | Anchor], config: TrainConfig) -> list[str] | None:
    """The anchors' labels in frame order, for category pairing (None for the paper's pairing)."""
    if config.pairing != "category":
        return None
    if not all(isinstance(a, Anchor) for a in anchors):
        raise ValueError('TrainConfig.pairing "category" needs the anchors\' labels: pass Anchor objects, not frame numbers')
    return [a.label for a in sorted(anchors, key=lambda a: a.frame)]


def train(
    frames: np.ndarray,
    anchors: Sequence[int | Anchor],
    config: TrainConfig,
    *,
    out_dir: str | os.PathLike,
    progress: ProgressFn | None = None,
    should_stop: Callable[[], bool] | None = None,
    resume_from: str | os.PathLike | None = None,
    device: str | torch.device | None = None,
) -> TrainResult:
    """Train an encoder on ``frames`` (N, H, W, 3) uint8 (array or memmap) from anchor frames.

    Writes ``out_dir/checkpoint.pt`` every epoch, on cancel (``should_stop()`` is asked before every
    step) and at the end. ``progress(step, total, loss, eta_s)`` is called after every step.
    ``resume_from`` continues a run from its checkpoint; only ``config.steps`` may differ.
    """
    _check_frames(frames)
    plan = anchor_windows(_anchor_frames(anchors), int(frames.shape[0]), config.delta, guard=config.guard)
    return _train(frames, plan, anchors, config, out_dir=out_dir, progress=progress, should_stop=should_stop,
                  resume_from=resume_from, device=device)


def train_on_videos(
    videos: Sequence[tuple[np.ndarray, Sequence[Anchor]]],
    config: TrainConfig,
    *,
    out_dir: str | os.PathLike,
    progress: ProgressFn | None = None,
    should_stop: Callable[[], bool] | None = None,
    resume_from: str | os.PathLike | None = None,
    device: str | torch.device | None = None,
) -> TrainResult:
    """``train`` on several videos at once, each ``(frames, anchors)``: batches draw anchors from
    every video, a query's positive from its own window and its negatives from the neighbouring
    windows of its own video (``sampling.video_windows``); category pairing takes positives and
    negatives from any video. The checkpoint records the anchors as frames of the videos laid end
    to end. One video trains exactly as ``train`` does."""
    if not videos:
        raise ValueError("train_on_videos needs one video at least")
    for frames, _ in videos:
        _check_frames(frames)
    if len(videos) == 1:
        return train(videos[0][0], videos[0][1], config, out_dir=out_dir, progress=progress, should_stop=should_stop,
                     resume_from=resume_from, device=device)
    lengths = [int(f.shape[0]) for f, _ in videos]
    plan = video_windows([_anchor_frames(a) for _, a in videos], lengths, config.delta, guard=config.guard)
    offsets = np.cumsum([0] + lengths)
    pooled = [Anchor(int(offsets[v]) + int(a.frame), a.label) if isinstance(a, Anchor) else int(offsets[v]) + int(a)
              for v, (_, anchors) in enumerate(videos) for a in anchors]
    return _train(ConcatenatedFrames([f for f, _ in videos]), plan, pooled, config, out_dir=out_dir, progress=progress,
                  should_stop=should_stop, resume_from=resume_from, device=device)


def _check_frames(frames) -> None:
    if not isinstance(frames, np.ndarray) or frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        shape = getattr(frames, "shape", None)
        raise ValueError(f"frames must be a (N, H, W, 3) uint8 array, got {type(frames).__name__} of shape {shape}")


def _train(
    frames: np.ndarray | ConcatenatedFrames,
    plan: WindowPlan,
    anchors: Sequence[int | Anchor],
    config: TrainConfig,
    *,
    out_dir: str | os.PathLike,
    progress: ProgressFn | None,
    should_stop: Callable[[], bool] | None,
    resume_from: str | os.PathLike | None,
    device: str | torch.device | None,
) -> TrainResult:
    """The training loop over the windows of ``plan`` (frames numbered as ``frames`` is indexed)."""
    started = time.perf_counter()
    device = resolve_device(device)
    n_frames = int(frames.shape[0])
    anchor_frames = _anchor_frames(anchors)
    label_names = _window_labels(anchors, config)
    window_labels = None if label_names is None else [sorted(set(label_names)).index(x) for x in label_names]
    if config.pairing == "window" and config.negatives != "batch":
        plan.check_neighbours()
    for note in plan.notes:
        log.info("sampling: %s", note)
    steps_per_epoch = math.ceil(plan.total_frames / config.batch_queries)

    # Seed everything, build the model and optimiser.
    torch.manual_seed(config.seed)
    np_rng = np.random.default_rng(config.seed)  # sampling and augmentation: one stream to checkpoint
    model = build_encoder(config.encoder_config())
    if config.pretrained_path:
        loaded = load_pretrained(model, config.pretrained_path)
        log.info("loaded %d pretrained tensors from %s", len(loaded), config.pretrained_path)
    model.to(device).train()
    optimizer = make_optimizer(model, config)
    step, losses = 0, []

    if resume_from is not None:
        ckpt = read_checkpoint(resume_from)
        _check_resume(ckpt, config, anchor_frames, n_frames)
        if ckpt.get("anchor_labels") != label_names:
            raise CheckpointError("cannot resume: the checkpoint was trained on anchors with other labels")
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        step, losses = int(ckpt["step"]), list(ckpt["losses"])
        np_rng.bit_generator.state = ckpt["numpy_rng"]
        torch.set_rng_state(ckpt["torch_rng"])
        log.info("resumed at step %d from %s", step, resume_from)

    def checkpoint() -> Path:
        return save_checkpoint(Path(out_dir) / CHECKPOINT_NAME, {
            "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
            "config": asdict(config), "model": model.state_dict(), "optimizer": optimizer.state_dict(),
            "step": step, "losses": losses, "anchors": anchor_frames, "n_frames": n_frames,
            "anchor_labels": label_names,
            "numpy_rng": np_rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
        })

    # The loop.
    first_step, loop_started = step, time.perf_counter()
    cancelled = False
    while step < config.steps:
        if should_stop is not None and should_stop():
            cancelled = True
            break
        for group in optimizer.param_groups:  # from the step alone, so a resumed run continues exactly
            group["lr"] = learning_rate(config, step)
        losses.append(train_step(model, optimizer, frames, plan, config, np_rng, device, window_labels))
        step += 1
        if progress is not None:
            per_step = (time.perf_counter() - loop_started) / (step - first_step)
            progress(step, config.steps, losses[-1], per_step * (config.steps - step))
        if step % steps_per_epoch == 0 and step < config.steps:
            checkpoint()
    path = checkpoint()
    return TrainResult(path, losses, step, time.perf_counter() - started, cancelled, list(plan.notes))
