"""Training runs and predictions: wires the method (``annotator``) to the store.

A run trains an encoder on one video's frame cache from its anchors, then embeds every frame,
computes DS against the training frames, builds one SCP per category and stores the labels. A
``transfer`` run trains no encoder: it fits a feature space on the video's cached backbone and
odometry features (annotator.method.transfer) and embeds with that. Everything a later
prediction needs lives in the run folder:

    cache/<fingerprint>/features-strideS.npz  a video's transfer features (any run reuses them)
    cache/<fingerprint>/ahead-strideS.npz     its lane-ahead features (runs with ahead_weight > 0)
    runs/run-NNNN/checkpoint.pt           encoder (atomic, written every epoch), or the fitted space
    runs/run-NNNN/embeddings-vVVV.npy     z of every frame of video VVV (training video first)
    runs/run-NNNN/profiles.npz            scp(c) rows, class centroids, typical frames, codes,
                                          bins, sigma, labelling rule, smoothing seconds
"""

from __future__ import annotations

import fcntl
import json
import os
import time
from contextlib import contextmanager, suppress
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from annotator.core.anchors import Anchor, anchors_from_labels, reference_labels
from annotator.core.atomic import write_atomically
from annotator.core.errors import ScenemarkError, UserError
from annotator.media.framecache import FrameCache, open_cache
from annotator.method.confidence import (
    Calibration,
    calibration_error,
    doubt_features,
    error_auroc,
    errors_found,
    held_out_calibration,
)
from annotator.method.ds import DEFAULT_BINS, ds_histograms
from annotator.method.embed import embed_frames, encoder_from_weights, load_model, save_embeddings
from annotator.method.evaluation import VERDICT_FROM_CODE, evaluate, mismatch_spans
from annotator.method.features import feature_stride
from annotator.method.labelling import (
    DEFAULT_MIN_MEMBERS,
    DEFAULT_SIGMA,
    RULES,
    Profiles,
    build_profiles,
    category_similarity_matrix,
    class_centroids,
    fit_centroid_calibration,
    frame_scores,
    js_divergence_matrix,
    smoothing_window,
)
from annotator.method.sampling import MIN_ANCHORS
from annotator.method.train import (
    TrainConfig,
    TrainResult,
    amx_is_usable,
    config_from_dict,
    resolve_device,
    train_on_videos,
)
from annotator.method.transfer import (
    MotionGate,
    RawFeatures,
    TransferConfig,
    TransferModel,
    ahead_appearance,
    anchors_moved_earlier,
    fit_transfer_on,
    gated_labels,
    load_ahead_features,
    load_raw_features,
    load_transfer_checkpoint,
    raw_features,
    save_ahead_features,
    saved_feature_rows,
    save_raw_features,
    save_transfer_checkpoint,
    with_ahead,
)
from store import Run, Store, Video

from .paths import DataDir

StepProgress = Callable[[int, int, float, float], None]  # step, total, loss, eta_s
FrameProgress = Callable[[int, int], None]  # done, total
PRESETS = ("fast", "paper", "transfer")
TRANSFER_PRESET = "transfer"  # a frozen backbone and the odometry's motion (annotator.method.transfer)
AUTO_PRESET = "auto"  # what a run trains when nobody says: choose_preset
PRESET_ENV = "SCENEMARK_PRESET"  # names the preset "auto" stands for on this machine, overriding the choice


class PipelineError(UserError):
    """A run or prediction that cannot be made as asked (no cache, too few anchors …)."""


# The fast preset's labelling (beyond the paper, docs/method.md section 5): nearest class
# centroid, scores averaged over a centred 2 s window before the argmin.
FAST_RULE = "centroid"
FAST_SMOOTH_SECONDS = 2.0
FAST_MIRROR_AVERAGE = True  # the fast preset trains with mirrors: embed both views (annotator.method.embed)


@dataclass(frozen=True)
class ProfileConfig:
    """How frames are labelled (paper §III-D, and the options beyond it); stored with every run.

    ``bins``, ``sigma``, ``min_members``: DS and Algorithm 1 (the SCPs are built for every run).
    ``rule``: "ds_scp" (the paper's argmin JS), "centroid" (nearest class-mean embedding) or
    "calibrated" (the centroids' cosines through a softmax fitted on the training frames).
    ``smooth_seconds``: per-category scores are averaged over a centred window this long before
    the argmin (0 = per frame, the paper's); online labels then arrive half a window late.
    ``mirror_average``: every frame is embedded with its mirror image (annotator.method.embed), for
    this run's training video and every video it labels, offline and online.
    """

    bins: int = DEFAULT_BINS
    sigma: float = DEFAULT_SIGMA
    min_members: int = DEFAULT_MIN_MEMBERS
    rule: str = "ds_scp"
    smooth_seconds: float = 0.0
    mirror_average: bool = False

    def __post_init__(self) -> None:
        if self.rule not in RULES:
            raise PipelineError(f"labelling rule {self.rule!r}: expected one of {', '.join(RULES)}")
        if not 0 <= self.smooth_seconds <= 60:
            raise PipelineError(f"smooth_seconds: expected 0 to 60 seconds, got {self.smooth_seconds!r}")


@dataclass
class RunHooks:
    """Callbacks a caller (CLI progress bar, background job) may pass; all optional."""

    train_progress: StepProgress | None = None
    embed_progress: FrameProgress | None = None
    should_stop: Callable[[], bool] | None = None
    # "training", "embedding", "profiling", "storing"; a transfer run: "features", "fitting", "profiling", "storing"
    stage: Callable[[str], None] | None = None

    def say(self, stage: str) -> None:
        if self.stage is not None:
            self.stage(stage)


@dataclass(frozen=True)
class RunOutcome:
    """The finished run row and the labelling of its training video."""

    run: Run
    labels: np.ndarray | None
    notes: list[str] = field(default_factory=list)


def video_cache(data: DataDir, video: Video) -> FrameCache:
    """The frame cache of a stored video, or PipelineError saying how to rebuild it."""
    cache = open_cache(data.cache, video.fingerprint)
    if cache is None:
        raise PipelineError(f"video {video.id} ({video.name}): its frame cache is missing; run: scenemark ingest {video.path}")
    return cache


@dataclass(frozen=True)
class PresetChoice:
    """The preset a run trains and why (printed by the CLI, shown beside the page's Train button)."""

    preset: str
    reason: str


def choose_preset(device: str | None = None, environ: dict | None = None) -> PresetChoice:
    """What ``auto`` (the default) trains here: ``fast`` where its 800 steps take minutes (a CUDA
    GPU, or a CPU with AMX), ``transfer`` elsewhere, where the fast preset would take about 20
    minutes and transfer one or two (bench/retrain.py; README "Presets"). SCENEMARK_PRESET names
    a preset to use instead, so that a team, or a test suite, gets the same one on every machine."""
    environ = os.environ if environ is None else environ
    named = environ.get(PRESET_ENV, "").strip()
    if named:
        if named not in PRESETS:
            raise PipelineError(f"{PRESET_ENV}={named!r}: expected one of {', '.join(PRESETS)}")
        return PresetChoice(named, f"{PRESET_ENV}={named}")
    import torch

    dev = torch.device(device) if device is not None else torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if dev.type == "cuda":
        return PresetChoice("fast", "a CUDA GPU trains the fast preset in minutes")
    if amx_is_usable(dev):
        return PresetChoice("fast", "this CPU has AMX: the fast preset trains in about 4 minutes")
    return PresetChoice(TRANSFER_PRESET, "this CPU has no AMX, where the fast preset takes about 20 minutes "
                                         "and transfer one or two; ask for fast to wait for it")


def resolve_preset(preset: str, device: str | None = None) -> PresetChoice:
    """``preset`` as given, or for ``auto`` the machine's choice (:func:`choose_preset`)."""
    if preset == AUTO_PRESET:
        return choose_preset(device)
    if preset not in PRESETS:
        raise PipelineError(f"preset {preset!r}: expected {AUTO_PRESET} or one of {', '.join(PRESETS)}")
    return PresetChoice(preset, "asked for")


def config_class_for(preset: str) -> type:
    """The dataclass a preset's training settings are: TransferConfig for transfer, else TrainConfig."""
    if preset not in PRESETS:
        raise PipelineError(f"preset {preset!r}: expected one of {', '.join(PRESETS)}")
    return TransferConfig if preset == TRANSFER_PRESET else TrainConfig


def train_config_for(preset: str, fps: float, **overrides) -> TrainConfig | TransferConfig:
    """The preset's settings for a video at ``fps`` (delta derives from fps), with overrides
    (those that are None are ignored; one the preset does not have is a PipelineError)."""
    cls = config_class_for(preset)
    given = {k: v for k, v in overrides.items() if v is not None}
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(given) - known)
    if unknown:
        raise PipelineError(f"the {preset} preset has no option {unknown[0]!r}; it has {', '.join(sorted(known))}")
    if cls is TransferConfig:
        return TransferConfig(**given)
    make = TrainConfig.paper if preset == "paper" else TrainConfig.fast
    return make(fps=fps, **given)


_SETTING_TYPES = {"int": int, "float": float, "str": str, "str | None": str}


def parse_settings(preset: str, pairs: list[str]) -> dict:
    """``["FIELD=VALUE", ...]`` (the CLI's ``--set``) -> overrides of the preset's config, each
    VALUE read as its field's type; a malformed pair, an unknown field or a bad value is a
    PipelineError naming it and what was expected."""
    cls = config_class_for(preset)
    types = {f.name: str(f.type) for f in fields(cls)}
    out = {}
    for pair in pairs:
        name, sep, raw = pair.partition("=")
        if not sep or not name:
            raise PipelineError(f"--set {pair!r}: expected FIELD=VALUE")
        if name not in types:
            raise PipelineError(f"--set {pair!r}: the {preset} preset has no option {name!r}; it has {', '.join(sorted(types))}")
        kind = _SETTING_TYPES.get(types[name])
        if kind is None:
            raise PipelineError(f"--set {pair!r}: {name} ({types[name]}) cannot be set from the command line")
        try:
            out[name] = kind(raw)
        except ValueError:
            raise PipelineError(f"--set {pair!r}: {name} expects {'an integer' if kind is int else 'a number'}") from None
    return out


def profile_config_for(preset: str, **overrides) -> ProfileConfig:
    """The preset's labelling: the paper's DS/SCP per frame for ``paper``; for ``fast`` the
    nearest class centroid smoothed over FAST_SMOOTH_SECONDS, on mirror-averaged embeddings.
    Overrides that are None are ignored."""
    if preset not in PRESETS:
        raise PipelineError(f"preset {preset!r}: expected one of {', '.join(PRESETS)}")
    fast = {"rule": FAST_RULE, "smooth_seconds": FAST_SMOOTH_SECONDS, "mirror_average": FAST_MIRROR_AVERAGE}
    transfer = {"rule": FAST_RULE, "smooth_seconds": FAST_SMOOTH_SECONDS}  # a mirror would swap left for right: no
    base = {"fast": fast, TRANSFER_PRESET: transfer}.get(preset, {})
    return ProfileConfig(**{**base, **{k: v for k, v in overrides.items() if v is not None}})


def run_codes(store: Store, anchors, typical: dict[str, int]) -> list[str]:
    """Categories a run can learn: those (in project order) that have an anchor or a typical frame."""
    used = {a.label for a in anchors} | set(typical)
    return [c.code for c in store.categories() if c.code in used]


def embeddings_path(data: DataDir, run_id: int, video_id: int) -> Path:
    return data.run_dir(run_id) / f"embeddings-v{video_id:04d}.npy"


def training_embeddings(data: DataDir, run: Run, mmap: bool = False) -> np.ndarray:
    """z of every training frame of ``run``: its training videos' embeddings one after the other
    (the frames DS histograms and SCPs are measured against)."""
    parts = [np.load(embeddings_path(data, run.id, v), mmap_mode="r" if mmap else None) for v in run.training_videos]
    return parts[0] if len(parts) == 1 else np.concatenate(parts)


def profiles_path(data: DataDir, run_id: int) -> Path:
    """The run's profiles.npz (see ``save_profiles``)."""
    return data.run_dir(run_id) / "profiles.npz"


def check_anchor_count(video: Video, anchors) -> None:
    """PipelineError unless the video has the MIN_ANCHORS anchors training needs."""
    if len(anchors) < MIN_ANCHORS:
        raise PipelineError(f"video {video.id} ({video.name}) has {len(anchors)} anchors; training needs at least {MIN_ANCHORS}")


def check_training_anchors(videos: list[Video], anchor_sets: list) -> None:
    """PipelineError unless the training videos' anchors can train a run: one video needs
    MIN_ANCHORS; of several, each needs one at least (a video without anchors has no reference to
    train on) and all of them MIN_ANCHORS together."""
    if len(videos) == 1:
        return check_anchor_count(videos[0], anchor_sets[0])
    for video, anchors in zip(videos, anchor_sets):
        if not anchors:
            raise PipelineError(f"video {video.id} ({video.name}) has no anchors; leave it out of the training videos "
                                "or mark some first")
    total = sum(len(a) for a in anchor_sets)
    if total < MIN_ANCHORS:
        raise PipelineError(f"the {len(videos)} training videos have {total} anchors together; training needs at least {MIN_ANCHORS}")


def create_training_run(store: Store, video: Video | list[Video], preset: str, config: TrainConfig | TransferConfig,
                        profile: ProfileConfig) -> Run:
    """A queued run row holding the configuration and the anchor revision(s) it will train on.
    ``video`` may be a list: a run on several videos, the first one its ``video_id``; each
    video's anchors are read when the run starts."""
    videos = video if isinstance(video, list) else [video]
    settings = {"train": asdict(config), "profile": asdict(profile)}
    if len(videos) == 1:
        return store.create_run(videos[0].id, preset, settings, anchor_revision=store.anchor_revision(videos[0].id))
    return store.create_run([v.id for v in videos], preset, settings)


@dataclass(frozen=True)
class TrainingSet:
    """A run's training videos read together: each video's frame cache and snapshot, and where
    each one's frames start in their concatenation (the pooled arrays a run fits on)."""

    videos: list[Video]
    caches: list[FrameCache]
    snapshots: list

    @property
    def starts(self) -> list[int]:
        """First frame of each video in the concatenation."""
        return np.concatenate([[0], np.cumsum([c.n_frames for c in self.caches])[:-1]]).astype(int).tolist()

    @property
    def n_frames(self) -> int:
        return int(sum(c.n_frames for c in self.caches))

    def pooled_reference(self, codes: list[str], lag_frames: int = 0) -> np.ndarray:
        """Reference labels of all frames, video after video, the anchors moved ``lag_frames``
        earlier (frames of the first video; the others by the same time)."""
        fps0 = self.videos[0].fps
        return np.concatenate([
            reference_labels(anchors_moved_earlier(s.anchors, int(round(lag_frames * v.fps / fps0))), c.n_frames, codes)
            for v, c, s in zip(self.videos, self.caches, self.snapshots)])

    def pooled_typical(self) -> dict[str, int]:
        """Typical frames as frames of the concatenation (the first video that has one wins)."""
        out: dict[str, int] = {}
        for start, snap in zip(self.starts, self.snapshots):
            for code, frame in snap.typical_frames.items():
                out.setdefault(code, start + int(frame))
        return out

    def split(self, rows: np.ndarray) -> list[np.ndarray]:
        """Pooled per-frame ``rows`` cut back into one array per video."""
        return np.split(np.asarray(rows), self.starts[1:])


def execute_run(store: Store, data: DataDir, run_id: int, hooks: RunHooks | None = None, device: str | None = None) -> RunOutcome:
    """Train, embed, profile and label the training video(s) of a queued run; the row tracks each outcome.

    A run on several videos trains on all of them (an encoder: windows from every video, negatives
    from the same video's neighbouring windows, ``train_on_videos``; transfer: one feature space and
    one gate from their frames pooled), builds its centroids and SCPs from all their anchor
    segments, and labels each video on its own (smoothing never crosses from one video into the
    next), storing the predictions of each."""
    hooks = hooks or RunHooks()
    run = store.get_run(run_id)
    videos = [store.get_video(v) for v in run.training_videos]
    transfer = run.preset == TRANSFER_PRESET
    config = TransferConfig(**run.config["train"]) if transfer else config_from_dict(run.config["train"])
    profile = ProfileConfig(**run.config["profile"])
    snapshots = [store.training_snapshot(v.id) for v in videos]
    store.update_run(run.id, status="running", anchor_revisions={s.video.id: s.anchor_revision for s in snapshots})
    try:
        check_training_anchors(videos, [s.anchors for s in snapshots])
        training = TrainingSet(videos, [video_cache(data, v) for v in videos], snapshots)
        all_anchors = [a for snap in snapshots for a in snap.anchors]
        codes = run_codes(store, all_anchors, training.pooled_typical())
        out_dir = data.run_dir(run.id)
        gate, motions = None, [None] * len(videos)
        if transfer:
            result, zs, gate, motions = _fit_transfer_run(data, training, config, out_dir, hooks, device)
        else:
            hooks.say("training")
            result = train_on_videos(
                # Anchor objects: category pairing needs their labels
                [(c.model_frames, list(snap.anchors)) for c, snap in zip(training.caches, snapshots)],
                config,
                out_dir=out_dir,
                progress=hooks.train_progress,
                should_stop=hooks.should_stop,
                device=device,
            )
        if result.cancelled:
            # A transfer run cancelled before its fit has no checkpoint to point at.
            saved = str(result.checkpoint_path) if result.checkpoint_path.exists() else None
            run = store.update_run(run.id, status="cancelled", checkpoint_path=saved)
            return RunOutcome(run, None, result.notes)

        def stopped() -> RunOutcome | None:
            # A cancel that arrives after training still stops the run between stages.
            if hooks.should_stop is not None and hooks.should_stop():
                cancelled = store.update_run(run.id, status="cancelled", checkpoint_path=str(result.checkpoint_path))
                return RunOutcome(cancelled, None, result.notes + ["cancelled after training"])
            return None

        if (out := stopped()) is not None:
            return out
        if not transfer:
            hooks.say("embedding")
            model = load_model(result.checkpoint_path, device=device)
            zs = [embed_frames(model, c.model_frames, progress=hooks.embed_progress, device=device,
                               mirror_average=profile.mirror_average) for c in training.caches]
        z_paths = [save_embeddings(embeddings_path(data, run.id, v.id), z) for v, z in zip(videos, zs)]
        z = zs[0] if len(zs) == 1 else np.concatenate(zs)

        if (out := stopped()) is not None:
            return out
        hooks.say("profiling")
        ref = training.pooled_reference(codes)
        # Profiles and centroids from the segments where the driver meant them: a transfer run's
        # gate found how late the anchors are (0 for other runs); the review's reference stays as marked.
        fit_ref = training.pooled_reference(codes, 0 if gate is None else gate.lag_frames)
        ds = ds_histograms(z, z, bins=profile.bins)
        pooled_typical = training.pooled_typical()
        typical = {i: pooled_typical.get(code) for i, code in enumerate(codes)}
        profiles = build_profiles(ds, typical, fit_ref, sigma=profile.sigma, min_members=profile.min_members)
        centroids = class_centroids(z, fit_ref, len(codes), fallback_frames=dict(enumerate(profiles.typical_frames)))

        def calibration_of(fitted_centroids: np.ndarray, fit_labels: np.ndarray) -> np.ndarray | None:
            return fit_centroid_calibration(z, fit_labels, fitted_centroids) if profile.rule == "calibrated" else None

        calibration = calibration_of(centroids, fit_ref)
        save_profiles(profiles_path(data, run.id), profiles, centroids, codes, profile, calibration)
        windows = [smoothing_window(profile.smooth_seconds, v.fps) for v in videos]

        def scores_of(fitted_profiles: Profiles, fitted_centroids: np.ndarray,
                      fitted_calibration: np.ndarray | None) -> np.ndarray:
            if profile.rule == "ds_scp":
                return js_divergence_matrix(ds, fitted_profiles.profiles)  # the DS above, not a second one
            return frame_scores(profile.rule, z, centroids=fitted_centroids, calibration=fitted_calibration)

        def labels_of(pooled_scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            # Each video labelled on its own: the smoothing window never spans two videos.
            parts = [gated_labels(sc, w, codes, m, gate) for sc, w, m in zip(training.split(pooled_scores), windows, motions)]
            return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])

        scores = scores_of(profiles, centroids, calibration)
        labels, divergences = labels_of(scores)

        def fold_labels(fit_labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            # The same rule fitted on a fold's reference alone (its held-out segments are -1).
            if profile.rule == "ds_scp":
                fold_scores = scores_of(build_profiles(ds, typical, fit_labels, sigma=profile.sigma,
                                                       min_members=profile.min_members), centroids, None)
            else:
                fold_centroids = class_centroids(z, fit_labels, len(codes), fallback_frames=dict(enumerate(profiles.typical_frames)))
                fold_scores = scores_of(profiles, fold_centroids, calibration_of(fold_centroids, fit_labels))
            return fold_scores, labels_of(fold_scores)[0]

        # Leave one clip out of a joined video, or one video out of several: the held-out part is
        # then as new to the fold as another drive would be.
        if len(videos) > 1:
            clip_starts = training.starts
        else:
            clip_starts = [c.start_frame for c in store.clips(videos[0].id)] or None
        calibration = held_out_calibration(fit_ref, videos[0].fps, fold_labels, clip_starts=clip_starts)
        confidence = None if calibration is None else calibration.confidence(doubt_features(scores, labels, videos[0].fps))

        hooks.say("storing")
        per_video = list(zip(videos, training.split(labels), training.split(divergences),
                             [None] * len(videos) if confidence is None else training.split(confidence)))
        for video, video_labels, video_divergences, video_confidence in per_video:
            store.put_predictions(run.id, video.id, video_labels, video_divergences, codes=codes, confidence=video_confidence)
            carry_verdicts(store, run.id, video.id)
        anchor_frames = [start + a.frame for start, snap in zip(training.starts, snapshots) for a in snap.anchors]
        metrics = {
            "losses": [float(x) for x in result.losses],
            "train_seconds": result.seconds,
            "sampling_notes": result.notes,
            "profile_notes": profiles.notes,
            "typical_frames": dict(zip(codes, profiles.typical_frames)),
            "typical_auto_chosen": dict(zip(codes, profiles.auto_chosen)),
            "codes": codes,
            "s_tilde": _nan_to_none(category_similarity_matrix(z, ref, len(codes))),
            "motion_gate": None if gate is None else asdict(gate),
            "calibration": None if calibration is None else asdict(calibration),
            "training_video": evaluate(labels, ref, len(codes), codes=codes, anchor_frames=anchor_frames),
        }
        if len(videos) > 1:
            metrics["training_videos"] = {
                str(v.id): evaluate(lab, r, len(codes), codes=codes, anchor_frames=[a.frame for a in snap.anchors])
                for v, lab, r, snap in zip(videos, training.split(labels), training.split(ref), snapshots)}
        run = store.update_run(
            run.id, status="done", checkpoint_path=str(result.checkpoint_path), embeddings_path=str(z_paths[0]), metrics=metrics
        )
        return RunOutcome(run, labels, result.notes + profiles.notes)
    except BaseException as exc:
        store.update_run(run.id, status="failed", error=f"{type(exc).__name__}: {exc}")
        raise


FEATURES_WAIT_STAGE = "features: waiting for the page's pass"  # a job's stage while prefetch.py computes them


def features_path(data: DataDir, video: Video, stride: int) -> Path:
    """Where a video's raw transfer features live: beside its frame cache, so they go with it."""
    return data.cache / video.fingerprint / f"features-stride{stride}.npz"


def ahead_features_path(data: DataDir, video: Video, stride: int) -> Path:
    """Where its lane-ahead features live (a run with ``ahead_weight`` > 0): a file of their own,
    beside the frame's, so runs without them keep their cache."""
    return features_path(data, video, stride).with_name(f"ahead-stride{stride}.npz")


FEATURE_PARTS = ("features", "ahead")  # the frame's features, the lane ahead's: each file has a lock of its own
LOCK_POLL_S = 0.25  # how often a process waiting for another's features looks at the lock and its progress


@contextmanager
def features_lock(data: DataDir, video: Video, on_wait: Callable[[], None] | None = None,
                  part: str = "features", while_waiting: Callable[[], None] | None = None) -> Iterator[None]:
    """Held while a process computes or reads one part of ``video``'s transfer features (``part``:
    "features", the frame's, or "ahead", the lane ahead's): a training worker that starts while
    the page's background pass (``server.runs.prefetch``) is computing them waits for that pass
    (calling ``on_wait`` once, then ``while_waiting`` every ``LOCK_POLL_S``) and reads its files
    instead of computing them a second time. Each part has its own lock, so a run that needs only
    the frame's features goes on as soon as those are saved, while the pass goes on to the lane
    ahead. The lock is the kernel's (flock), so a process that dies releases it."""
    if part not in FEATURE_PARTS:
        raise ValueError(f"part: expected one of {FEATURE_PARTS}, got {part!r}")
    path = data.cache / video.fingerprint / f"{part}.lock"
    try:
        f = open(path, "a+b")
    except OSError:  # a cache this process cannot write: it cannot save features either, only read them
        yield
        return
    with f:
        waited = False
        while True:
            try:
                fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                hook = while_waiting if waited else on_wait
                if hook is not None:
                    hook()
                waited = True
                time.sleep(LOCK_POLL_S)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def features_progress_path(data: DataDir, video: Video, part: str) -> Path:
    """Where the process computing one part of ``video``'s features says how far it is, "done
    total", so that a process waiting for it (``features_lock``) can show the same progress."""
    return data.cache / video.fingerprint / f"{part}.progress"


def read_features_progress(path: Path) -> tuple[int, int] | None:
    """(done, total) from a progress file, or None when there is none or it cannot be read."""
    try:
        done, total = (int(x) for x in path.read_text().split())
    except (OSError, ValueError):
        return None
    return (done, total) if 0 <= done <= total else None


def _progress_shared_at(path: Path, progress: FrameProgress | None) -> FrameProgress:
    """``progress``, also written to ``path`` (at most every LOCK_POLL_S, and the last call) for
    a process waiting on the lock; a write that fails only leaves the waiter without a bar."""
    last = [0.0]

    def report(done: int, total: int) -> None:
        if progress is not None:
            progress(done, total)
        now = time.monotonic()
        if now - last[0] >= LOCK_POLL_S or done >= total:
            last[0] = now
            try:  # replaced whole, so a reader never sees half; no fsync: it is gone after the pass
                tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
                tmp.write_text(f"{done} {total}")
                os.replace(tmp, path)
            except OSError:
                pass
    return report


@contextmanager
def _progress_file(path: Path) -> Iterator[None]:
    """Held by the lock's holder while it computes a part: the progress file goes first (one left
    by a process that was killed mid-pass would show a waiter its figure until this one writes)
    and last, whether the pass ends or fails. Only a waiter's bar depends on it, so a file that
    cannot be removed never fails the pass."""
    with suppress(OSError):
        path.unlink(missing_ok=True)
    try:
        yield
    finally:
        with suppress(OSError):
            path.unlink(missing_ok=True)


class FeaturesWaitStopped(ScenemarkError):
    """A run was asked to stop while it waited for another process's features."""


def _while_waiting(path: Path, progress: FrameProgress | None,
                   should_stop: Callable[[], bool] | None) -> Callable[[], None]:
    """What a waiting process calls while another computes: the other's progress, as its own; and
    FeaturesWaitStopped when it is asked to stop (a cancel need not wait for the whole pass)."""

    def poll() -> None:
        if should_stop is not None and should_stop():
            raise FeaturesWaitStopped(f"stopped while waiting for {path.stem} of another process")
        seen = read_features_progress(path) if progress is not None else None
        if seen is not None:
            progress(*seen)
    return poll


def features_cached(data: DataDir, video: Video, ahead: bool = False) -> bool:
    """Whether ``video_features`` would read ``video``'s features (``ahead``: the lane ahead's too)
    from its cache without computing anything."""
    stride = feature_stride(video.fps)
    if saved_feature_rows(features_path(data, video, stride), "appearance") != video.frame_count:
        return False
    return not ahead or saved_feature_rows(ahead_features_path(data, video, stride), "ahead") == video.frame_count


def video_features(data: DataDir, video: Video, cache: FrameCache | None = None, *,
                   progress: FrameProgress | None = None, device: str | None = None,
                   precision: str = "auto", ahead: bool = False,
                   on_wait: Callable[[], None] | None = None,
                   should_stop: Callable[[], bool] | None = None) -> RawFeatures:
    """The backbone and odometry features of every frame of ``video``, computed once and cached
    (whatever the precision asked later: bf16 and fp32 features agree to a cosine of 0.999).
    ``ahead``: with the lane-ahead features after the appearance (a run with ``ahead_weight`` > 0),
    cached in a file of their own, so the runs without them keep theirs. One process at a time
    computes a video's features (``features_lock``; ``on_wait`` is called when another holds it);
    the others wait, showing its progress through their own ``progress``, and read them; one whose
    ``should_stop`` turns true while it waits gets FeaturesWaitStopped."""
    cache = cache or video_cache(data, video)
    stride = feature_stride(cache.fps)
    n, dev = cache.n_frames, resolve_device(device)

    def part_of(part: str, path: Path, load, rows_of, compute, save):
        # One part under its own lock: read it when saved for every frame, else compute and save it.
        shown = features_progress_path(data, video, part)
        with features_lock(data, video, on_wait, part=part, while_waiting=_while_waiting(shown, progress, should_stop)):
            value = load(path)
            if value is None or rows_of(value) != n:
                with _progress_file(shown):
                    value = compute(_progress_shared_at(shown, progress))
                    save(path, value)
        return value

    raw = part_of("features", features_path(data, video, stride), load_raw_features, lambda r: r.n_frames,
                  lambda shared: raw_features(cache.model_frames, cache, cache.fps, stride, progress=shared,
                                              device=dev, precision=precision),
                  save_raw_features)
    if not ahead:
        return raw
    rows = part_of("ahead", ahead_features_path(data, video, stride), load_ahead_features, len,
                   lambda shared: ahead_appearance(cache.model_frames, stride, progress=shared, device=dev,
                                                   precision=precision),
                   save_ahead_features)
    return with_ahead(raw, rows)


def _fit_transfer_run(data: DataDir, training: TrainingSet, config: TransferConfig, out_dir: Path, hooks: RunHooks,
                      device: str | None) -> tuple[TrainResult, list[np.ndarray], MotionGate | None, list[np.ndarray]]:
    """A transfer run's "training": each training video's features (cached after the first run),
    the fitted feature space as checkpoint.pt, and per video its embeddings and motion; and the gate."""
    started = time.perf_counter()
    hooks.say("features")
    raws = []

    def stopped() -> tuple[TrainResult, list[np.ndarray], MotionGate | None, list[np.ndarray]]:
        return TrainResult(out_dir / "checkpoint.pt", [], 0, time.perf_counter() - started, True), [], None, []

    for video, cache in zip(training.videos, training.caches):
        try:
            raws.append(video_features(data, video, cache, progress=hooks.embed_progress, device=device,
                                       precision=config.precision, ahead=config.ahead_weight > 0,
                                       on_wait=lambda: hooks.say(FEATURES_WAIT_STAGE), should_stop=hooks.should_stop))
        except FeaturesWaitStopped:
            return stopped()
        if hooks.should_stop is not None and hooks.should_stop():
            return stopped()
    hooks.say("fitting")
    model = fit_transfer_on([(raw, list(s.anchors), v.fps) for raw, s, v in zip(raws, training.snapshots, training.videos)],
                            config)
    out_dir.mkdir(parents=True, exist_ok=True)
    pooled = [Anchor(start + a.frame, a.label) for start, s in zip(training.starts, training.snapshots) for a in s.anchors]
    path = save_transfer_checkpoint(out_dir / "checkpoint.pt", model, pooled, training.n_frames)
    return (TrainResult(path, [], 0, time.perf_counter() - started, False), [model.embed(raw) for raw in raws], model.gate,
            [raw.motion for raw in raws])


def save_profiles(path: Path, profiles: Profiles, centroids: np.ndarray, codes: list[str], config: ProfileConfig,
                  calibration: np.ndarray | None = None) -> None:
    """profiles.npz, written through a temp file so a reader never sees half of it (``calibration``:
    the calibrated rule's, stored empty for the other rules)."""
    write_atomically(
        path,
        lambda f: np.savez(
            f,
            profiles=profiles.profiles,
            centroids=centroids,
            typical_frames=np.asarray(profiles.typical_frames),
            auto_chosen=np.asarray(profiles.auto_chosen),
            codes=np.asarray(codes),
            bins=config.bins,
            sigma=config.sigma,
            rule=config.rule,
            smooth_seconds=config.smooth_seconds,
            mirror_average=config.mirror_average,
            calibration=np.zeros(0) if calibration is None else np.asarray(calibration, dtype=np.float64),
        ),
    )


@dataclass(frozen=True)
class StoredProfiles:
    """What a finished run labels with: SCPs, class centroids, codes and the labelling settings."""

    profiles: np.ndarray
    codes: list[str]
    bins: int
    centroids: np.ndarray | None = None  # None in runs made before the centroid rule existed
    rule: str = "ds_scp"
    smooth_seconds: float = 0.0
    mirror_average: bool = False  # how this run embeds every video (annotator.method.embed)
    calibration: np.ndarray | None = None  # the calibrated rule's [beta, b_c ...]; None for the other rules

    def scores(self, z: np.ndarray, z_train: np.ndarray) -> np.ndarray:
        """Per-frame scores (N, C) of embeddings ``z`` under this run's rule, before smoothing."""
        return frame_scores(self.rule, z, train_z=z_train, profiles=self.profiles, bins=self.bins, centroids=self.centroids,
                            calibration=self.calibration)


def load_profiles(path: Path) -> StoredProfiles:
    """A run's profiles.npz; PipelineError with the OSError's message when it cannot be read (a run
    folder removed by hand)."""
    try:
        opened = np.load(path)
    except OSError as exc:
        raise PipelineError(str(exc)) from exc
    with opened as f:
        extra = {}
        if "rule" in f:
            extra = {"centroids": f["centroids"], "rule": str(f["rule"]), "smooth_seconds": float(f["smooth_seconds"]),
                     "mirror_average": bool(f["mirror_average"])}
            if "calibration" in f and f["calibration"].size:
                extra["calibration"] = np.asarray(f["calibration"], dtype=np.float64)
        return StoredProfiles(f["profiles"], [str(c) for c in f["codes"]], int(f["bins"]), **extra)


def finished_run(store: Store, run_id: int) -> Run:
    run = store.get_run(run_id)
    if run.status != "done":
        raise PipelineError(f"run {run_id} is {run.status}; predictions need a finished (done) run")
    return run


def predict_video(
    store: Store, data: DataDir, run_id: int, video_id: int, *, progress: FrameProgress | None = None, device: str | None = None
) -> np.ndarray:
    """Label every frame of a stored video with a finished run (DS against the run's training frames)."""
    run = finished_run(store, run_id)
    video = store.get_video(video_id)
    model = run_model(store, data, run.id)
    z = video_embeddings(store, data, run, video, progress=progress, device=device)
    motion = None
    if model.transfer is not None and model.transfer.gate is not None:
        motion = video_features(data, video, device=device).motion  # cached by video_embeddings
    labels, divergences, confidence = model.label(z, motion, video.fps)
    store.put_predictions(run.id, video.id, labels, divergences, codes=model.stored.codes, confidence=confidence)
    carry_verdicts(store, run.id, video.id)
    return labels


@dataclass(frozen=True)
class RunModel:
    """Everything a finished run labels a video with, as plain data that pickles: what
    ``scenemark label --ray`` sends to each worker through Ray's object store (no shared
    filesystem). ``predict_video`` labels with it too, so both give the same labels."""

    run_id: int
    preset: str
    stored: StoredProfiles
    z_train: np.ndarray | None  # the training frames' embeddings, for the DS/SCP rule (None for the centroid rule)
    calibration: Calibration | None
    transfer: "TransferModel | None" = None  # a transfer run's fitted space and gate
    encoder: dict | None = None  # an encoder run's config and weights (annotator.method.embed.encoder_weights)

    def embed(self, cache: FrameCache, *, features: RawFeatures | None = None, progress: FrameProgress | None = None,
              device: str | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """(z, motion) of every frame of a frame cache: a transfer run embeds ``features`` (computed
        from the cache when None), an encoder run embeds the model frames; motion is None unless
        the run's gate needs it."""
        if self.transfer is not None:
            config = self.transfer.config
            raw = features
            if raw is None:
                stride = feature_stride(cache.fps)
                raw = raw_features(cache.model_frames, cache, cache.fps, stride, progress=progress,
                                   device=resolve_device(device), precision=config.precision)
                if config.ahead_weight > 0:
                    raw = with_ahead(raw, ahead_appearance(cache.model_frames, stride, progress=progress,
                                                           device=resolve_device(device), precision=config.precision))
            return self.transfer.embed(raw), (raw.motion if self.transfer.gate is not None else None)
        model = encoder_from_weights(self.encoder, device=device)
        return embed_frames(model, cache.model_frames, progress=progress, device=device,
                            mirror_average=self.stored.mirror_average), None

    def label(self, z: np.ndarray, motion: np.ndarray | None, fps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(labels, the smoothed scores stored as divergences, confidence or None) of a video's ``z``."""
        scores = self.stored.scores(z, None if self.z_train is None else np.asarray(self.z_train))
        gate = None if self.transfer is None else self.transfer.gate
        labels, divergences = gated_labels(scores, smoothing_window(self.stored.smooth_seconds, fps), self.stored.codes,
                                           motion, gate)
        confidence = None if self.calibration is None else self.calibration.confidence(doubt_features(scores, labels, fps))
        return labels, divergences, confidence


def run_model(store: Store, data: DataDir, run_id: int) -> RunModel:
    """The ``RunModel`` of a finished run, read from its run folder."""
    from annotator.method.embed import encoder_weights

    run = finished_run(store, run_id)
    stored = load_profiles(profiles_path(data, run.id))
    z_train = training_embeddings(data, run) if stored.rule == "ds_scp" else None
    transfer = load_transfer_checkpoint(run.checkpoint_path) if run.preset == TRANSFER_PRESET else None
    encoder = None if transfer is not None else encoder_weights(run.checkpoint_path)
    return RunModel(run.id, run.preset, stored, z_train, run_calibration(run), transfer, encoder)


def carry_verdicts(store: Store, run_id: int, video_id: int) -> tuple[int | None, int]:
    """Keep the review of an earlier run where the new one labels alike (issue 16): a verdict is
    about (video, span, reference label, predicted label), so every verdict of the newest earlier
    run with verdicts on this video whose span is a mismatch span of this run too, with the same
    predicted labels on it (the reference is today's anchors for both), is copied to this run,
    each reviewer's with its author and note. Returns (the run carried from or None, spans carried)."""
    new = store.predictions(run_id, video_id)
    if new is None:
        return None, 0
    earlier = [r for r in store.list_runs(status="done") if r.id < run_id and store.verdicts(r.id, video_id)]
    if not earlier:
        return None, 0
    source = max(earlier, key=lambda r: r.id)
    old = store.predictions(source.id, video_id)
    if old is None or list(old.codes) != list(new.codes):
        return source.id, 0
    video = store.get_video(video_id)
    ref = reference_labels(store.anchors(video_id), video.frame_count, list(new.codes))
    new_pred = np.full(video.frame_count, -1, np.int64)
    new_pred[np.asarray(new.frames)] = np.asarray(new.label_index)
    old_pred = np.full(video.frame_count, -1, np.int64)
    old_pred[np.asarray(old.frames)] = np.asarray(old.label_index)
    spans = set(mismatch_spans(new_pred, ref))
    already = {(v.start_frame, v.end_frame) for v in store.verdicts(run_id, video_id)}
    carried: set[tuple[int, int]] = set()
    # Oldest first, so the span's verdict ends up the latest reviewer's, as it was.
    for v in sorted(store.reviewer_verdicts(source.id, video_id), key=lambda v: v.updated_at):
        span = (v.start_frame, v.end_frame)
        if span in spans and span not in already and np.array_equal(new_pred[span[0]:span[1] + 1], old_pred[span[0]:span[1] + 1]):
            store.set_verdict(run_id, video_id, span[0], span[1], v.verdict, v.note, v.author)
            carried.add(span)
    return source.id, len(carried)


def flipped_spans(store: Store, run_id: int, other_run_id: int, video_id: int) -> list[tuple[int, int]]:
    """Runs of frames whose predicted label differs between two runs on one video (both must have
    labelled it): what a retrain changed, for review."""
    a, b = store.predictions(run_id, video_id), store.predictions(other_run_id, video_id)
    if a is None or b is None:
        raise PipelineError(f"runs {run_id} and {other_run_id} must both have labelled video {video_id}")
    codes = list(a.codes)
    left = np.asarray(a.label_index)
    right = np.asarray([codes.index(c) if c in codes else -2 for c in b.labels])
    differ = (left != right).astype(np.int8)
    edges = np.diff(np.concatenate([[0], differ, [0]]))
    return [(int(s), int(e) - 1) for s, e in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1))]


PRE_ANNOTATE_MIN_SECONDS = 1.0  # a predicted segment shorter than this joins its neighbour


def anchors_from_run(store: Store, run_id: int, video_id: int, *, author: str,
                     min_seconds: float = PRE_ANNOTATE_MIN_SECONDS, replace: bool = False) -> list[Anchor]:
    """Pre-annotate a video from a run's labels of it: one anchor at the start of each predicted
    segment (segments shorter than ``min_seconds`` joining their neighbour), stored as the video's
    anchors in one undo step, for the driver to correct. Refused on a video that has anchors
    unless ``replace``, and without the run's predictions for the video."""
    video = store.get_video(video_id)
    pred = store.predictions(run_id, video.id)
    if pred is None:
        raise PipelineError(f"run {run_id} has no labels for video {video.id} ({video.name}); label it first: "
                            f"scenemark predict {run_id} {video.id}")
    if store.anchors(video.id) and not replace:
        raise PipelineError(f"video {video.id} ({video.name}) already has {len(store.anchors(video.id))} anchors; "
                            "pre-annotating would replace them (ask for it: --replace)")
    if not 0 <= min_seconds <= 60:
        raise PipelineError(f"min_seconds {min_seconds!r}: expected 0 to 60 seconds")
    min_frames = max(1, int(round(min_seconds * video.fps)))
    index = np.full(video.frame_count, -1, np.int64)
    index[np.asarray(pred.frames)] = np.asarray(pred.label_index)
    anchors = anchors_from_labels(index, list(pred.codes), min_frames=min_frames)
    store.replace_anchors(video.id, anchors, None, author)
    return anchors


def run_calibration(run: Run) -> Calibration | None:
    """The confidence calibration a finished run fitted on its own anchors (None for runs made
    before there was one, or whose anchors left too few frames to hold out)."""
    found = (run.metrics or {}).get("calibration")
    return None if found is None else Calibration.from_dict(found)


def video_embeddings(
    store: Store, data: DataDir, run: Run, video: Video, *, progress: FrameProgress | None = None, device: str | None = None
) -> np.ndarray:
    """z of every frame of ``video`` under the run's encoder, computed once and kept in the run folder."""
    path = embeddings_path(data, run.id, video.id)
    if path.exists():
        return np.load(path)
    cache = video_cache(data, video)
    if run.preset == TRANSFER_PRESET:  # as execute_run decides; the checkpoint's own format says the same
        model = load_transfer_checkpoint(run.checkpoint_path)
        z = model.embed(video_features(data, video, cache, progress=progress, device=device, precision=model.config.precision,
                                       ahead=model.config.ahead_weight > 0))
    else:
        model = load_model(run.checkpoint_path, device=device)
        mirror = load_profiles(profiles_path(data, run.id)).mirror_average
        z = embed_frames(model, cache.model_frames, progress=progress, device=device, mirror_average=mirror)
    save_embeddings(path, z)
    return z


def report(store: Store, data: DataDir, run_id: int, video_id: int | None = None) -> dict:
    """Table I (TP/AG/FN/unreviewed from stored verdicts), accuracy, confusion and S̃ for one video."""
    run = finished_run(store, run_id)
    video = store.get_video(video_id if video_id is not None else run.video_id)
    pred = store.predictions(run.id, video.id)
    if pred is None:
        raise PipelineError(f"run {run.id} has no predictions for video {video.id}; run: scenemark predict {run.id} {video.id}")
    codes = list(pred.codes)
    anchors = store.anchors(video.id)
    unknown = sorted({a.label for a in anchors} - set(codes))
    # Reference labels of categories the run never learned count as mismatches of their own index.
    all_codes = codes + unknown
    ref = reference_labels(anchors, video.frame_count, all_codes)
    spans = [(v.start_frame, v.end_frame, VERDICT_FROM_CODE[v.verdict]) for v in store.verdicts(run.id, video.id)]
    result = evaluate(
        np.asarray(pred.label_index), ref, len(all_codes), codes=all_codes, verdicts=spans, anchor_frames=[a.frame for a in anchors]
    )
    z = video_embeddings(store, data, run, video)
    result["s_tilde"] = _nan_to_none(category_similarity_matrix(z, ref, len(all_codes)))
    result["confidence"] = confidence_report(pred.confidence, np.asarray(pred.label_index), ref, run_calibration(run))
    result["run"] = run.id
    result["video"] = {"id": video.id, "name": video.name, "frames": video.frame_count}
    result["training_video"] = run.trains_on(video.id)
    return result


def confidence_report(confidence: np.ndarray | None, pred: np.ndarray, ref: np.ndarray,
                      calibration: Calibration | None) -> dict | None:
    """How sure the run is of this video and how well that finds its mismatches with the
    reference: the mean confidence, and over the frames with a reference label, the share of the
    mismatched frames among the 10/20/50 % least sure (beside frame order) and the AUROC."""
    if confidence is None:
        return None
    known = ref >= 0
    wrong = pred[known] != ref[known]
    return {
        "mean": float(confidence.mean()),
        "calibration": None if calibration is None else asdict(calibration),
        "reference_frames": int(known.sum()),
        "mismatches_found": errors_found(confidence[known], wrong),
        "mismatch_auroc": error_auroc(confidence[known], wrong),
        "calibration_error": calibration_error(confidence[known], ~wrong),
    }


def _nan_to_none(m: np.ndarray) -> list:
    return [[None if not np.isfinite(x) else float(x) for x in row] for row in np.asarray(m)]


def dumps(obj: dict) -> str:
    return json.dumps(obj, indent=2, allow_nan=False)


def online_labeler(store: Store, data: DataDir, run_id: int, device: str | None = None):
    """A labeler of streams for a finished run, its codes, and the run's smoothing in seconds
    (turn it into frames with the source's fps). An encoder run gives an ``OnlineLabeler`` (its
    encoder, training embeddings, SCPs, centroids and rule), a transfer run a ``TransferLabeler``
    (its fitted space, gate and centroids); both start streams with ``stream(fps, window)``."""
    from annotator.method.online import OnlineLabeler
    from annotator.method.transfer_stream import TransferLabeler

    run = finished_run(store, run_id)
    stored = load_profiles(profiles_path(data, run.id))
    if run.preset == TRANSFER_PRESET:
        labeler = TransferLabeler(load_transfer_checkpoint(run.checkpoint_path), stored.centroids, tuple(stored.codes),
                                  device=device, calibration=stored.calibration, rule=stored.rule,
                                  train_z=training_embeddings(data, run) if stored.rule == "ds_scp" else None,
                                  profiles=stored.profiles, bins=stored.bins)
        return labeler, stored.codes, stored.smooth_seconds
    z_train = training_embeddings(data, run)
    model = load_model(run.checkpoint_path, device=device)
    labeler = OnlineLabeler(
        model, z_train, stored.profiles, stored.bins, device=device, rule=stored.rule, centroids=stored.centroids,
        calibration=stored.calibration, mirror_average=stored.mirror_average,
    )
    return labeler, stored.codes, stored.smooth_seconds
