"""How sure a run is of each frame's label: a calibrated confidence from the anchors alone.

A frame's doubt has two parts that carry to new drives (docs/method.md 5e has the measurements):

- the *margin*: the second-best category's score minus the best one's, on the per-frame scores
  before smoothing and the motion gate (``doubt_features``); a frame between two centroids is one
  the run could easily have labelled otherwise;
- the distance to the nearest change of the predicted label, in seconds: a late or early boundary
  is the commonest mistake, and it lies next to a change.

``fit_calibration`` maps the two to the probability that the label is right by a logistic
regression (Platt scaling), fitted on frames the labelling did not see: ``held_out_calibration``
holds out every k-th anchor segment in turn, labels it from the other segments with the run's
own rule, and compares with the segment's label. So a confidence of 0.8 means "of such frames of
the training video, when their segment was left out, 80 % came out right". On a new drive the run
is less often right than on its own video, so the figure is optimistic there; the ranking is what
review uses (``bench/generalise.py`` reports both).

Pure numpy; the rule that turns reference labels into scores is passed in as a function.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from ..core.errors import UserError

DEFAULT_FOLDS = 5
MIN_HELD_OUT_FRAMES = 20  # fewer held-out frames than this give no calibration
FEATURES = ("margin", "log1p_change_distance_s")


class ConfidenceError(UserError):
    """Scores, labels or a calibration of the wrong shape or out of range."""


def score_margin(scores: np.ndarray) -> np.ndarray:
    """(N,) second-lowest minus lowest of each row of (N, C) scores, lower = closer (>= 0);
    0 for every frame when there is only one category."""
    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] < 1:
        raise ConfidenceError(f"scores: expected shape (frames, categories), got {s.shape}")
    if s.shape[1] < 2:
        return np.zeros(s.shape[0])
    two = np.partition(s, 1, axis=1)[:, :2]
    return two[:, 1] - two[:, 0]


def change_distance(labels: np.ndarray) -> np.ndarray:
    """(N,) frames from each frame to the nearest change of label (a change lies between frames
    i and i + 1, so the frames either side are 0.5 from it); +inf when the labels never change."""
    lab = np.asarray(labels)
    if lab.ndim != 1:
        raise ConfidenceError(f"labels: expected a 1-D array, got shape {lab.shape}")
    changes = np.flatnonzero(lab[1:] != lab[:-1]) + 0.5
    if changes.size == 0:
        return np.full(lab.shape[0], np.inf)
    i = np.arange(lab.shape[0], dtype=np.float64)
    after = np.searchsorted(changes, i)
    before_d = np.abs(i - changes[np.clip(after - 1, 0, changes.size - 1)])
    after_d = np.abs(changes[np.clip(after, 0, changes.size - 1)] - i)
    return np.minimum(before_d, after_d)


def doubt_features(scores: np.ndarray, labels: np.ndarray, fps: float) -> np.ndarray:
    """(N, 2) per frame: the margin of the raw ``scores`` (before smoothing and gate) and
    log(1 + seconds to the nearest change of ``labels``), capped at log(1 + 60 s)."""
    if not fps > 0:
        raise ConfidenceError(f"fps: expected > 0, got {fps!r}")
    margin = score_margin(scores)
    if margin.shape[0] != np.asarray(labels).shape[0]:
        raise ConfidenceError(f"scores cover {margin.shape[0]} frames, labels {np.asarray(labels).shape[0]}")
    seconds = np.minimum(change_distance(labels) / fps, 60.0)
    return np.stack([margin, np.log1p(seconds)], axis=1)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))  # = 1 / (1 + exp(-x)), without overflow


@dataclass(frozen=True)
class Calibration:
    """P(label right) = sigmoid(weights · features + bias), features as ``doubt_features``."""

    weights: tuple[float, ...]
    bias: float
    held_out_frames: int  # frames the fit saw (each labelled with its segment left out)
    held_out_accuracy: float  # their share labelled right
    folds: int
    held_out: str = "segments"  # what each fold left out: "segments" (segment_folds) or "clips" (clip_folds)

    def confidence(self, features: np.ndarray) -> np.ndarray:
        """(N,) probabilities in [0, 1] for (N, len(weights)) ``features``."""
        f = np.asarray(features, dtype=np.float64)
        if f.ndim != 2 or f.shape[1] != len(self.weights):
            raise ConfidenceError(f"features: expected shape (frames, {len(self.weights)}), got {f.shape}")
        return _sigmoid(f @ np.asarray(self.weights) + self.bias)

    @classmethod
    def from_dict(cls, d: dict) -> "Calibration":
        """The calibration ``dataclasses.asdict`` wrote (a run's metrics keep it as JSON)."""
        try:
            return cls(tuple(float(w) for w in d["weights"]), float(d["bias"]), int(d["held_out_frames"]),
                       float(d["held_out_accuracy"]), int(d["folds"]), str(d.get("held_out", "segments")))
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfidenceError(f"calibration {d!r}: expected weights, bias, held_out_frames, "
                                  f"held_out_accuracy and folds") from exc


def fit_calibration(features: np.ndarray, correct: np.ndarray, *, l2: float = 1.0, folds: int = 0,
                    iterations: int = 50, held_out: str = "segments") -> Calibration:
    """Logistic regression of ``correct`` (N,) bool on ``features`` (N, F) by Newton's method, with
    every weight >= 0: a wider margin or a change further away never makes a label less sure.

    The training video can teach the opposite (a joined video's held-out segments are labelled by
    the other segments of their own clip, so they come out wrong far from any change; issue 14's
    real clips), and that would rank a new drive's doubt backwards; a feature whose weight comes
    out negative is dropped and the rest refitted. The L2 penalty ``l2`` (on the weights and the
    bias) keeps the fit finite when the held-out frames are all right, all wrong, or separable."""
    x = np.asarray(features, dtype=np.float64)
    y = np.asarray(correct, dtype=np.float64)
    if x.ndim != 2 or y.shape != (x.shape[0],) or x.shape[0] == 0:
        raise ConfidenceError(f"features {x.shape} and correct {y.shape}: expected (N, F) and (N,), N >= 1")
    if not np.isfinite(x).all():
        raise ConfidenceError("features: expected finite values")
    design = np.concatenate([x, np.ones((x.shape[0], 1))], axis=1)
    used = np.ones(design.shape[1], bool)
    while True:
        w = np.zeros(design.shape[1])
        w[used] = _logistic_newton(design[:, used], y, l2, iterations)
        negative = used[:-1] & (w[:-1] < 0)
        if not negative.any():
            break
        used[np.flatnonzero(negative)[np.argmin(w[:-1][negative])]] = False  # the most negative first
    return Calibration(tuple(float(v) for v in w[:-1]), float(w[-1]), int(x.shape[0]), float(y.mean()), int(folds),
                       held_out)


def _logistic_newton(design: np.ndarray, y: np.ndarray, l2: float, iterations: int) -> np.ndarray:
    w = np.zeros(design.shape[1])
    penalty = l2 * np.eye(design.shape[1])
    for _ in range(iterations):
        p = _sigmoid(design @ w)
        gradient = design.T @ (p - y) + penalty @ w
        hessian = (design * (p * (1 - p))[:, None]).T @ design + penalty
        step = np.linalg.solve(hessian, gradient)
        w -= step
        if np.abs(step).max() < 1e-10:
            break
    return w


def anchor_segments(reference: np.ndarray) -> list[tuple[int, int, int]]:
    """(start, stop, label) of each run of equal reference labels >= 0, stop exclusive."""
    ref = np.asarray(reference)
    bounds = np.flatnonzero(np.diff(ref) != 0) + 1
    starts = np.concatenate([[0], bounds])
    stops = np.concatenate([bounds, [ref.shape[0]]])
    return [(int(a), int(b), int(ref[a])) for a, b in zip(starts, stops) if b > a and ref[a] >= 0]


def segment_folds(reference: np.ndarray, n_folds: int) -> list[np.ndarray]:
    """Boolean masks of the frames each fold holds out: the anchor segments of every category
    with at least two segments, dealt round-robin in frame order (a category's only segment is
    never held out: nothing else would teach the labelling that category). Empty folds dropped."""
    if n_folds < 2:
        raise ConfidenceError(f"n_folds: expected >= 2, got {n_folds!r}")
    ref = np.asarray(reference)
    segments = anchor_segments(ref)
    per_label = np.bincount([s[2] for s in segments]) if segments else np.zeros(0, int)
    eligible = [s for s in segments if per_label[s[2]] >= 2]
    masks = []
    for k in range(n_folds):
        mask = np.zeros(ref.shape[0], bool)
        for start, stop, _ in eligible[k::n_folds]:
            mask[start:stop] = True
        if mask.any():
            masks.append(mask)
    return masks


def clip_folds(reference: np.ndarray, clip_starts: Sequence[int]) -> list[np.ndarray]:
    """Boolean masks, one per clip of a joined video (clips start at ``clip_starts``, the first at
    0): the clip's labelled frames whose category is also labelled in another clip, so that each
    fold is labelled as a new drive would be, from the other drives only. A clip with no such
    frame gives no fold."""
    ref = np.asarray(reference)
    n = ref.shape[0]
    bounds = sorted({int(b) for b in clip_starts if 0 < int(b) < n})
    edges = [0, *bounds, n]
    masks = []
    for a, b in zip(edges[:-1], edges[1:]):
        inside = np.zeros(n, bool)
        inside[a:b] = True
        elsewhere = np.unique(ref[~inside & (ref >= 0)])
        held = inside & np.isin(ref, elsewhere)
        if held.any():
            masks.append(held)
    return masks


LabelFold = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]  # reference -> (raw scores (N, C), labels (N,))


def held_out_calibration(reference: np.ndarray, fps: float, label_fold: LabelFold,
                         n_folds: int = DEFAULT_FOLDS, clip_starts: Sequence[int] | None = None) -> Calibration | None:
    """The calibration of a run from its own anchors, or None when too few frames can be held out.

    ``label_fold(reference_without_the_fold)`` must label every frame with the run's rule fitted
    on those reference labels only (-1 = no label) and return the raw scores and the labels (the
    index of the category, as ``reference``). Each fold's held-out frames give their doubt
    features and whether their label matches the reference. The folds are ``clip_folds`` when
    ``clip_starts`` splits a joined video into clips that give at least two (a held-out segment's
    neighbours in its own clip look more like it than any other drive does, so segment folds
    would test the run on an easier question than a new drive asks), else ``segment_folds``."""
    ref = np.asarray(reference)
    features: list[np.ndarray] = []
    correct: list[np.ndarray] = []
    masks, held_out = (clip_folds(ref, clip_starts), "clips") if clip_starts is not None else ([], "segments")
    if len(masks) < 2:
        masks, held_out = segment_folds(ref, n_folds), "segments"
    for held in masks:
        scores, labels = label_fold(np.where(held, -1, ref))
        features.append(doubt_features(scores, labels, fps)[held])
        correct.append(np.asarray(labels)[held] == ref[held])
    if sum(len(c) for c in correct) < MIN_HELD_OUT_FRAMES:
        return None
    return fit_calibration(np.concatenate(features), np.concatenate(correct), folds=len(masks), held_out=held_out)


def ranked_by_doubt(confidence: np.ndarray) -> np.ndarray:
    """Frame indices, least confident first (ties in frame order)."""
    return np.argsort(np.asarray(confidence, dtype=np.float64), kind="stable")


def errors_found(confidence: np.ndarray, wrong: np.ndarray, shares: Sequence[float] = (0.1, 0.2, 0.5)) -> dict:
    """The share of the ``wrong`` frames among the least confident ``share`` of all frames, for each
    share; beside it what frame order finds (the first ``share`` of the frames), as a reviewer
    walking the drive from the start would. Both are None when no frame is wrong."""
    bad = np.asarray(wrong, dtype=bool)
    order = ranked_by_doubt(confidence)
    out = {}
    for share in shares:
        k = int(round(share * bad.size))
        if not bad.any():
            out[str(share)] = {"doubt": None, "frame_order": None}
            continue
        out[str(share)] = {"doubt": float(bad[order[:k]].sum() / bad.sum()), "frame_order": float(bad[:k].sum() / bad.sum())}
    return out


def error_auroc(confidence: np.ndarray, wrong: np.ndarray) -> float | None:
    """The probability that a wrong frame is less confident than a right one (ties count half);
    None without both kinds."""
    conf = np.asarray(confidence, dtype=np.float64)
    bad = np.asarray(wrong, dtype=bool)
    n_bad, n_ok = int(bad.sum()), int((~bad).sum())
    if n_bad == 0 or n_ok == 0:
        return None
    # Mann-Whitney U with midranks, on doubt = -confidence.
    order = np.argsort(-conf, kind="stable")
    ranks = np.empty(conf.size)
    sorted_doubt = -conf[order]
    _, first, counts = np.unique(sorted_doubt, return_index=True, return_counts=True)
    midranks = first + (counts + 1) / 2.0
    ranks[order] = np.repeat(midranks, counts)
    return float((ranks[bad].sum() - n_bad * (n_bad + 1) / 2) / (n_bad * n_ok))


def calibration_error(confidence: np.ndarray, correct: np.ndarray, bins: int = 10) -> float | None:
    """Expected calibration error: over ``bins`` equal-width confidence bins, the frame-weighted
    mean of |mean confidence − share right|; None for no frames."""
    conf = np.asarray(confidence, dtype=np.float64)
    ok = np.asarray(correct, dtype=np.float64)
    if conf.size == 0:
        return None
    which = np.minimum((conf * bins).astype(int), bins - 1)
    total = 0.0
    for b in range(bins):
        k = which == b
        if k.any():
            total += k.mean() * abs(conf[k].mean() - ok[k].mean())
    return float(total)
