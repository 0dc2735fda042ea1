"""Labelling many drives with one finished run: in this process, or one Ray task per drive.

``label_drives`` is what ``scenemark label RUN PATH... [--ray [ADDRESS]]`` runs. In process, each
drive is ingested (decoded into this data folder's frame cache, once) and labelled by
``pipeline.predict_video``. With Ray, the run's ``RunModel`` (its fitted space or encoder weights,
profiles, calibration) is put into Ray's object store once and every task gets it from there, not
from a shared filesystem; a task decodes its drive into a frame cache of its own (a temporary
folder on its worker, removed after), embeds and labels it there (on a GPU when the cluster lends
the task one: ``num_gpus``), and returns the video's description with its labels, scores and
confidence. The driver then stores each drive as it finishes: the video row (its frame cache is
built here only when someone ingests it to review it in the page) and its predictions, in one
transaction. Ray retries a task whose worker died (``max_retries``); a drive whose task still
fails, or that cannot be read, is reported by name and leaves no predictions, and the others land.

Ray is optional (``pip install -e ".[cluster]"``); without it the in-process path runs, and asking
for ``--ray`` says how to install it.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from annotator.core.errors import UserError
from store import Store

from .ingest import cache_for_source, ingest, open_any_source
from .paths import DataDir
from .pipeline import RunModel, finished_run, predict_video, run_model

RAY_EXTRA = 'pip install -e ".[cluster]"'  # installs ray[default] at the version pyproject pins
TASK_RETRIES = 3  # Ray's retries of a task whose worker process died


class FleetError(UserError):
    """Fleet labelling that cannot start (Ray missing, no cluster at the address)."""


@dataclass(frozen=True)
class LabelledDrive:
    """What a task sends back: the drive as ingest would store it, and its labels."""

    path: str
    name: str
    kind: str  # "file" or "images"
    fingerprint: str
    fps: float
    n_frames: int
    width: int
    height: int
    labels: np.ndarray
    divergences: np.ndarray
    confidence: np.ndarray | None


@dataclass(frozen=True)
class DriveOutcome:
    """One drive's result on the driver: the stored video id and its frame count, or the error."""

    path: str
    video_id: int | None = None
    name: str = ""
    frames: int = 0
    counts: dict | None = None  # label code -> frames
    error: str | None = None


def label_drive_file(model: RunModel, path: str, fps: float | None = None, device: str | None = None) -> LabelledDrive:
    """Decode ``path`` (a video file, image folder or join manifest) into a temporary frame cache,
    embed and label it with ``model``: the work of one fleet task, on whichever machine runs it.
    The same decode, features and labelling as ingest + ``predict_video``, so the same labels."""
    source_path = Path(path).resolve()
    with tempfile.TemporaryDirectory(prefix="scenemark-task-") as tmp:
        source = open_any_source(source_path, fps)
        cache, _ = cache_for_source(source, DataDir(Path(tmp) / "scenemark.db"), None)
        z, motion = model.embed(cache, device=device)
        labels, divergences, confidence = model.label(z, motion, cache.fps)
        return LabelledDrive(str(source_path), source_path.name, "images" if source_path.is_dir() else "file",
                             cache.fingerprint, cache.fps, cache.n_frames, cache.width, cache.height,
                             np.asarray(labels), np.asarray(divergences), None if confidence is None else np.asarray(confidence))


def store_labelled_drive(store: Store, run_id: int, drive: LabelledDrive, codes: list[str]) -> int:
    """The drive's video row (added when new, found by fingerprint otherwise) and its predictions."""
    video = store.add_video(drive.path, drive.name, drive.fingerprint, drive.fps, drive.n_frames, drive.width,
                            drive.height, kind=drive.kind)
    store.put_predictions(run_id, video.id, drive.labels, drive.divergences, codes=codes, confidence=drive.confidence)
    return video.id


def _counts(labels: np.ndarray, codes: list[str]) -> dict:
    return {c: int((np.asarray(labels) == i).sum()) for i, c in enumerate(codes)}


def label_drives(store: Store, data: DataDir, run_id: int, paths: Iterable[Path], *, fps: float | None = None,
                 ray_address: str | None | bool = False, device: str | None = None,
                 on_outcome: Callable[[DriveOutcome], None] | None = None,
                 progress: Callable[[int, int | None], None] | None = None,
                 task: Callable | None = None) -> list[DriveOutcome]:
    """Label every drive of ``paths`` with finished run ``run_id``; returns one outcome per drive in
    the order they finished (``on_outcome`` is called as each one does).

    ``ray_address`` False: in this process (ingest, then ``predict_video``; ``progress`` counts
    each drive's frames). None: a local Ray cluster (``ray.init()``); a string: join the cluster at
    that address. ``task`` replaces ``label_drive_file`` as the work of a Ray task (tests use it to
    kill a worker)."""
    paths = [Path(p) for p in paths]
    run = finished_run(store, run_id)
    if ray_address is False:
        return [_label_in_process(store, data, run.id, p, fps, device, on_outcome, progress) for p in paths]
    return _label_on_ray(store, data, run.id, paths, fps, ray_address, on_outcome, task or label_drive_file)


def _label_in_process(store: Store, data: DataDir, run_id: int, path: Path, fps: float | None, device: str | None,
                      on_outcome, progress) -> DriveOutcome:
    try:
        video = ingest(store, data, path, fps=fps, progress=progress).video
        labels = predict_video(store, data, run_id, video.id, progress=progress, device=device)
        codes = store.predictions(run_id, video.id).codes
        outcome = DriveOutcome(str(path), video.id, video.name, len(labels), _counts(labels, list(codes)))
    except UserError as exc:  # this drive only: the others still land
        outcome = DriveOutcome(str(path), error=str(exc))
    if on_outcome is not None:
        on_outcome(outcome)
    return outcome


def ray_module():
    """The ray package, or FleetError saying how to install it."""
    try:
        import ray
    except ImportError:
        raise FleetError(f"--ray needs Ray, an optional extra: {RAY_EXTRA}") from None
    return ray


def _label_on_ray(store: Store, data: DataDir, run_id: int, paths: list[Path], fps: float | None,
                  address: str | None, on_outcome, task: Callable) -> list[DriveOutcome]:
    ray = ray_module()
    started_here = not ray.is_initialized()
    if started_here:
        try:
            ray.init(address=address, log_to_driver=False) if address else ray.init(log_to_driver=False)
        except (ConnectionError, ValueError, RuntimeError) as exc:
            raise FleetError(f"--ray {address or ''}: could not start or join a Ray cluster: {exc}") from exc
    try:
        model = run_model(store, data, run_id)
        codes = list(model.stored.codes)
        gpus = 1 if ray.cluster_resources().get("GPU", 0) >= 1 else 0
        remote = ray.remote(num_cpus=1, num_gpus=gpus, max_retries=TASK_RETRIES)(task)
        model_ref = ray.put(model)  # once, into the object store; every task reads it from there
        pending = {remote.remote(model_ref, str(p.resolve()), fps, "cuda" if gpus else None): p for p in paths}
        outcomes: list[DriveOutcome] = []
        while pending:
            (done,), _ = ray.wait(list(pending), num_returns=1)
            path = pending.pop(done)
            try:
                drive = ray.get(done)
                video_id = store_labelled_drive(store, run_id, drive, codes)
                outcome = DriveOutcome(str(path), video_id, drive.name, drive.n_frames, _counts(drive.labels, codes))
            except UserError as exc:
                outcome = DriveOutcome(str(path), error=str(exc))
            except Exception as exc:  # a task that failed after its retries (ray.exceptions.RayError) or raised
                cause = getattr(exc, "cause", None)
                if isinstance(cause, UserError):
                    outcome = DriveOutcome(str(path), error=str(cause))
                else:
                    outcome = DriveOutcome(str(path), error=f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
            outcomes.append(outcome)
            if on_outcome is not None:
                on_outcome(outcome)
        return outcomes
    finally:
        if started_here:
            ray.shutdown()
