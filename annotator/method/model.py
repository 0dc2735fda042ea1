"""AlexNet-128 scene encoder and the InfoNCE loss (paper Sec. III-C.2, eq. 1).

The encoder is AlexNet's five convolutional stages with torchvision's layer shapes (so a
torchvision ``alexnet`` state dict's ``features.*`` loads onto it), AdaptiveAvgPool2d((6, 6)) so any
input from 64 px up gives the same 256x6x6 feature map, then a head to D dimensions, L2-normalised:
``sim(i, j) = z_i . z_j`` is the cosine similarity the paper uses.

Head: Linear(256*6*6 -> hidden) + ReLU + Linear(hidden -> D), without dropout, so training and
labelling compute the same function of an image (the similarities the loss shapes are the ones DS
later measures). hidden = 4096 matches AlexNet's fc6, so its pretrained weights can load too; the
fast preset uses hidden = 512: at 112 px the 9216x4096 layer and its Adam update were half the
step (0.63 s vs 0.30 s a step, measured under load).

``EncoderConfig.members`` > 1 builds an :class:`EncoderEnsemble` (the fast preset: three encoders
of half the channels), whose embedding is its members' side by side, scaled to unit length.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace
from typing import Mapping

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
MIN_INPUT_SIZE = 64  # below 63 px the third max-pool has no 3x3 window left
# InfoNCE temperature. On the MetaDrive drive (fast preset, 200 steps, one seed) tau = 0.05 / 0.1 /
# 0.2 gave same-vs-other-category similarity gaps 0.54 / 0.40 / 0.62 and 5-NN accuracy 0.57 / 0.57
# / 0.59, while two seeds at tau = 0.1 differ by 0.2 in the gap: no tau stood out, so the common
# contrastive default stays.
DEFAULT_TAU = 0.1


@dataclass(frozen=True)
class EncoderConfig:
    """Shape of the encoder: input side in pixels, embedding size D, channel width multiplier, head."""

    input_size: int = 224
    embed_dim: int = 128
    width: float = 1.0  # multiplies every conv's channels (1.0 = AlexNet)
    head_hidden: int = 4096  # 0 = a single Linear from the pooled features to D
    members: int = 1  # > 1: an EncoderEnsemble of this many independently initialised encoders

    def __post_init__(self) -> None:
        if int(self.input_size) != self.input_size or self.input_size < MIN_INPUT_SIZE:
            raise ValueError(f"input_size must be an integer >= {MIN_INPUT_SIZE} pixels, got {self.input_size!r}")
        if int(self.embed_dim) != self.embed_dim or self.embed_dim < 1:
            raise ValueError(f"embed_dim must be an integer >= 1, got {self.embed_dim!r}")
        if not 0 < self.width <= 4:
            raise ValueError(f"width must be in (0, 4], got {self.width!r}")
        if int(self.head_hidden) != self.head_hidden or self.head_hidden < 0:
            raise ValueError(f"head_hidden must be an integer >= 0, got {self.head_hidden!r}")
        if int(self.members) != self.members or self.members < 1:
            raise ValueError(f"members must be an integer >= 1, got {self.members!r}")

    @property
    def output_dim(self) -> int:
        """Length of the embedding the encoder outputs: D, or members x D for an ensemble."""
        return self.members * self.embed_dim


def _channels(width: float) -> tuple[int, int, int, int, int]:
    return tuple(max(8, int(round(c * width))) for c in (64, 192, 384, 256, 256))  # type: ignore[return-value]


class FrameEncoder(nn.Module):
    """What every encoder shares: uint8 frames in, ImageNet normalisation, ``embed``.

    Subclasses define ``forward`` ((B, 3, S, S) normalised float -> (B, output_dim) unit vectors)
    and ``member_embeddings`` (the same batch -> (members, B, D), what the loss trains).
    """

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__()
        self.config = config
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def normalize_uint8(
        self, x: torch.Tensor, gain: torch.Tensor | None = None, offset: torch.Tensor | None = None
    ) -> torch.Tensor:
        """uint8 (B, 3, H, W) -> ImageNet-normalised float in one fused pass (memory format kept).

        With per-image ``gain`` and ``offset`` (B,), the [0, 1] image becomes ``gain * x + offset``
        before normalising: how training applies brightness/contrast jitter at no extra cost.
        """
        scale = 1.0 / (255.0 * self.std)  # (1, 3, 1, 1)
        shift = -self.mean / self.std
        if gain is not None:
            g = gain.to(x.device, torch.float32).view(-1, 1, 1, 1)
            o = (torch.zeros_like(g) if offset is None else offset.to(x.device, torch.float32).view(-1, 1, 1, 1))
            scale, shift = scale * g, shift + o / self.std
        return torch.addcmul(shift, x.float(), scale)

    def preprocess(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 (B, H, W, 3) frames -> the normalised (B, 3, S, S) channels_last input of ``forward``.

        Frames not already ``input_size`` square are resized here with torch (antialiased bilinear);
        the embedding and training paths resize on the CPU with :func:`resize_frames` first.
        """
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != torch.uint8:
            raise ValueError(f"frames must be (B, H, W, 3) uint8 RGB, got {tuple(frames.shape)} {frames.dtype}")
        x = frames.permute(0, 3, 1, 2)  # a channels_last view of NHWC memory: no copy
        size = self.config.input_size
        if tuple(x.shape[-2:]) != (size, size):
            x = F.interpolate(x.float(), size=(size, size), mode="bilinear", antialias=True, align_corners=False)
            x = x.round_().clamp_(0, 255).to(torch.uint8)
        return self.normalize_uint8(x).contiguous(memory_format=torch.channels_last)

    def embed(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 (B, H, W, 3) frames -> (B, config.output_dim) unit vectors."""
        return self(self.preprocess(frames))


class AlexNetEncoder(FrameEncoder):
    """f_theta: RGB image -> L2-normalised z in R^D.

    ``forward`` takes a normalised float batch (B, 3, H, W); ``preprocess`` turns uint8 frames
    (B, H, W, 3) into that (ImageNet mean/std, resized to ``input_size`` if needed); ``embed`` does
    both.
    """

    def __init__(self, config: EncoderConfig = EncoderConfig()) -> None:
        if config.members != 1:
            raise ValueError(f"AlexNetEncoder is one encoder (members=1), got members={config.members}: use build_encoder")
        super().__init__(config)
        c1, c2, c3, c4, c5 = _channels(config.width)
        # Indices match torchvision's alexnet.features so its state-dict keys map one to one.
        self.features = nn.Sequential(
            nn.Conv2d(3, c1, kernel_size=11, stride=4, padding=2),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(kernel_size=3, stride=2),
            nn.Conv2d(c1, c2, kernel_size=5, padding=2),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(kernel_size=3, stride=2),
            nn.Conv2d(c2, c3, kernel_size=3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(c3, c4, kernel_size=3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(c4, c5, kernel_size=3, padding=1),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(kernel_size=3, stride=2),
        )
        self.avgpool = nn.AdaptiveAvgPool2d((6, 6))
        pooled = c5 * 6 * 6
        if config.head_hidden:
            self.head = nn.Sequential(
                nn.Linear(pooled, config.head_hidden), nn.ReLU(inplace=True),
                nn.Linear(config.head_hidden, config.embed_dim),
            )
        else:
            self.head = nn.Sequential(nn.Linear(pooled, config.embed_dim))
        init_weights(self)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) normalised float -> (B, D) unit vectors."""
        h = self.avgpool(self.features(x))
        z = self.head(torch.flatten(h, 1))
        return F.normalize(z.float(), dim=1)  # fp32 normalisation even under autocast

    def member_embeddings(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) -> (1, B, D): one member, so the training loop treats every encoder alike."""
        return self(x)[None]


class EncoderEnsemble(FrameEncoder):
    """``config.members`` AlexNet encoders, initialised one after another from the same seed.

    Beyond the paper (the fast preset, docs/method.md section 5c): each member is trained with its
    own loss on the same batches, and the ensemble's embedding is the members' embeddings side by
    side divided by sqrt(members), a unit vector of members x D whose dot product is the *mean* of
    the members' similarities. Everything downstream (DS, SCPs, centroids, S~) takes it unchanged.
    Independently initialised members make different mistakes on an unseen drive; averaging their
    similarities cancels part of that (a deep ensemble, Lakshminarayanan et al. 2017).
    """

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__(config)
        member = replace(config, members=1)
        self.members = nn.ModuleList(AlexNetEncoder(member) for _ in range(config.members))

    def member_embeddings(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) -> (members, B, D), each member's unit vectors."""
        return torch.stack([member(x) for member in self.members])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) normalised float -> (B, members x D) unit vectors."""
        # Concatenated straight from the members: stacking first would copy every embedding once more.
        return torch.cat([member(x) for member in self.members], dim=1) / math.sqrt(len(self.members))


def init_weights(model: nn.Module) -> None:
    """He (Kaiming) normal weights for every conv and linear layer, zero biases.

    Why: with PyTorch's default init the signal shrinks layer by layer through five convs and the
    head until z is the last layer's bias direction for every image: on the demo drives the
    initial embeddings of 90 different frames had mean pairwise cosine 0.995 (He init: 0.946, min
    0.87), so every logit of eq. (1) was equal, the loss sat at log(1 + n) and runs stayed collapsed
    there for hundreds of steps, or for good.
    """
    for module in model.modules():
        if isinstance(module, (nn.Conv2d, nn.Linear)):
            nn.init.kaiming_normal_(module.weight, mode="fan_in", nonlinearity="relu")
            nn.init.zeros_(module.bias)


def resize_frames(frames: np.ndarray, size: int) -> np.ndarray:
    """uint8 (B, H, W, 3) -> (B, size, size, 3) with cv2 INTER_AREA (unchanged when already that size).

    Area averaging is the correct low-pass for shrinking (224 -> 112 is an exact 2x2 mean) and on
    the CPU it is ~50x cheaper than torch's antialiased interpolate.
    """
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be (B, H, W, 3) uint8 RGB, got {frames.shape} {frames.dtype}")
    if frames.shape[1:3] == (size, size):
        return frames
    out = np.empty((frames.shape[0], size, size, 3), dtype=np.uint8)
    for i, frame in enumerate(frames):
        cv2.resize(frame, (size, size), dst=out[i], interpolation=cv2.INTER_AREA)
    return out


def build_encoder(config: EncoderConfig = EncoderConfig()) -> FrameEncoder:
    """A freshly initialised encoder (an :class:`EncoderEnsemble` when ``config.members`` > 1) in
    channels_last memory format."""
    model = AlexNetEncoder(config) if config.members == 1 else EncoderEnsemble(config)
    return model.to(memory_format=torch.channels_last)


# torchvision alexnet key -> ours. fc6 (classifier.1) only fits when head_hidden == 4096 at width 1.
_TORCHVISION_KEYS = {f"features.{i}.{p}": f"features.{i}.{p}" for i in (0, 3, 6, 8, 10) for p in ("weight", "bias")}
_TORCHVISION_KEYS.update({f"classifier.1.{p}": f"head.0.{p}" for p in ("weight", "bias")})


def load_pretrained(
    model: FrameEncoder, source: str | os.PathLike | Mapping[str, torch.Tensor]
) -> list[str]:
    """Copy torchvision-style alexnet weights (a local file or a state dict) into ``model``.

    All five conv stages (``features.{0,3,6,8,10}``) must be present and match in shape (so
    ``width`` must be 1.0); fc6 (``classifier.1``) is copied too when the head's first layer has its
    shape. Every member of an :class:`EncoderEnsemble` gets the same weights (their heads still
    differ). Returns our parameter names that were loaded. Nothing is downloaded.
    """
    if isinstance(source, Mapping):
        state = dict(source)
    else:
        if not os.path.isfile(source):
            raise ValueError(f"pretrained weights file {str(source)!r} does not exist")
        state = torch.load(source, map_location="cpu", weights_only=True)
        if not isinstance(state, Mapping):
            raise ValueError(f"{str(source)!r} holds a {type(state).__name__}, expected a state dict")
    state = {k.removeprefix("module."): v for k, v in state.items()}
    if isinstance(model, EncoderEnsemble):
        return [f"members.{i}.{name}" for i, member in enumerate(model.members) for name in load_pretrained(member, state)]
    ours = model.state_dict()
    loaded: dict[str, torch.Tensor] = {}
    for theirs, mine in _TORCHVISION_KEYS.items():
        required = theirs.startswith("features.")
        if theirs not in state:
            if required:
                raise ValueError(f"pretrained state dict lacks {theirs!r}; expected torchvision alexnet keys features.*")
            continue
        if tuple(state[theirs].shape) != tuple(ours[mine].shape):
            if required:
                raise ValueError(
                    f"pretrained {theirs!r} has shape {tuple(state[theirs].shape)}, the encoder needs "
                    f"{tuple(ours[mine].shape)} (pretrained weights need width=1.0)"
                )
            continue
        loaded[mine] = state[theirs]
    model.load_state_dict(loaded, strict=False)
    return sorted(loaded)


def info_nce_loss(
    z_query: torch.Tensor, z_positive: torch.Tensor, z_negatives: torch.Tensor, tau: float = DEFAULT_TAU
) -> torch.Tensor:
    """Eq. (1), mean over queries: -log( e^{q.q+/tau} / (e^{q.q+/tau} + sum_j e^{q.q-_j/tau}) ).

    Shapes: query (B, D), positive (B, D), negatives (B, n, D). Computed in fp32 with logsumexp
    (the same value, without overflow at small tau).
    """
    if tau <= 0:
        raise ValueError(f"tau must be > 0, got {tau!r}")
    if z_query.ndim != 2 or z_positive.shape != z_query.shape or z_negatives.ndim != 3 \
            or z_negatives.shape[0] != z_query.shape[0] or z_negatives.shape[2] != z_query.shape[1]:
        raise ValueError(
            f"expected query (B, D), positive (B, D), negatives (B, n, D); got {tuple(z_query.shape)}, "
            f"{tuple(z_positive.shape)}, {tuple(z_negatives.shape)}"
        )
    q, p, n = z_query.float(), z_positive.float(), z_negatives.float()
    pos = (q * p).sum(dim=1, keepdim=True)  # (B, 1)
    neg = torch.einsum("bd,bnd->bn", q, n)  # (B, n)
    logits = torch.cat([pos, neg], dim=1) / tau
    return (torch.logsumexp(logits, dim=1) - logits[:, 0]).mean()


def batch_info_nce_loss(
    z_query: torch.Tensor, z_positive: torch.Tensor, labels: torch.Tensor, tau: float = DEFAULT_TAU
) -> torch.Tensor:
    """Eq. (1) with the negatives taken from the batch (beyond the paper), symmetric over each pair.

    The 2B images are the B queries and their B positives. Each image i is scored against its
    partner (the positive) and against every image of the batch whose label differs from its own
    (the negatives); images of the same label other than the partner are left out of the sum, as
    they are neither. Mean over all 2B images of -log(e^{s(i,i+)/tau} / (e^{s(i,i+)/tau} + sum_neg e^{s(i,j)/tau})).
    Shapes: query (B, D), positive (B, D), labels (B,) integers; in fp32 with logsumexp.
    """
    if tau <= 0:
        raise ValueError(f"tau must be > 0, got {tau!r}")
    if z_query.ndim != 2 or z_positive.shape != z_query.shape or labels.shape != z_query.shape[:1]:
        raise ValueError(
            f"expected query (B, D), positive (B, D), labels (B,); got {tuple(z_query.shape)}, "
            f"{tuple(z_positive.shape)}, {tuple(labels.shape)}"
        )
    b = z_query.shape[0]
    z = torch.cat([z_query, z_positive]).float()  # (2B, D)
    lab = torch.cat([labels, labels])
    sim = z @ z.T / tau
    partner = torch.cat([torch.arange(b, 2 * b), torch.arange(b)]).to(z.device)
    keep = lab[:, None] != lab[None, :]  # the negatives
    keep[torch.arange(2 * b), partner] = True  # and each image's partner
    logits = sim.masked_fill(~keep, float("-inf"))
    pos = sim[torch.arange(2 * b), partner]
    return (torch.logsumexp(logits, dim=1) - pos).mean()
