"""Scene labelling from embeddings (paper Sec. III-D) and the category similarity S~ (Sec. IV-B).

Pure functions over L2-normalised embeddings ``z`` (N, D) and DS histograms (``ds.py`` makes those).

* ``js_divergence`` / ``js_divergence_matrix``: Jensen-Shannon divergence, base 2, in [0, 1].
* ``scene_category_profile``: Algorithm 1 (mean DS of the frames within JS < sigma of a typical
  frame), ``choose_typical_frame`` (medoid DS) when the operator picked none,
  ``build_profiles`` for every category and ``label_frames`` = argmin_c JS(ds(q), scp(c)).
* ``category_similarity_matrix``: S~(c1, c2), the mean pairwise similarity between two
  reference-label groups, via the exact identity mean(z_p . z_q) = mean(z_p) . mean(z_q).
* ``knn_window_labels``: a simpler labeller on the same embeddings, for comparison: vote of the
  k most similar frames in the anchor windows [k_i, k_i + delta].
* Beyond the paper: ``class_centroids`` / ``centroid_distances`` (the nearest class-mean rule),
  ``fit_centroid_calibration`` / ``calibrated_scores`` (the calibrated rule), ``frame_scores`` for
  every rule, ``smooth_over_time`` and its one-frame-at-a-time twin ``StreamSmoother``.
"""

from __future__ import annotations

import functools
import os
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
import torch

from ..core.anchors import window_bounds
from .ds import DEFAULT_BINS, ProfilingError, UnitEmbeddings, as_embeddings, ds_histograms

# JS-D threshold of Algorithm 1. Provisional: the paper gives no value; 0.05 (base 2) keeps
# frames whose DS is close to the typical frame's. Re-measure on real drives and change here.
DEFAULT_SIGMA = 0.05
# Algorithm 1 averages at least this many DS (the nearest by JS-D when fewer are within sigma),
# so a profile is never one frame's noise. 10 frames = a third of a second at 30 fps.
DEFAULT_MIN_MEMBERS = 10
# Medoid search for an automatic typical frame: pairwise JS over this many evenly spaced
# reference frames of the category (all of them when fewer). 512^2 x 50 bins ~ 13 M terms.
DEFAULT_MAX_CANDIDATES = 512
DEFAULT_JS_EPS = 1e-10
_JS_CHUNK_ELEMENTS = 2**22  # N x C x bins terms per js_divergence_matrix chunk

# How frames get their label: "ds_scp" is the paper's argmin_c JS(ds(q), scp(c)); "centroid"
# (beyond the paper) is the nearest reference-class mean embedding; "calibrated" the same
# centroids' cosines through a softmax fitted on the training frames (docs/method.md section 8).
# All give per-category scores where lower is closer, optionally smoothed over time before the argmin.
RULES = ("ds_scp", "centroid", "calibrated")

def _as_histograms(h: np.ndarray, name: str) -> np.ndarray:
    """Float64 copy of ``h`` (histograms along the last axis) with each normalised to sum 1."""
    a = np.asarray(h, dtype=np.float64)
    if a.ndim == 0 or a.shape[-1] == 0:
        raise ProfilingError(f"{name}: expected histograms along the last axis, e.g. (N, bins); got shape {a.shape}")
    if not np.isfinite(a).all() or (a < 0).any():
        raise ProfilingError(f"{name}: histograms must be finite and non-negative")
    sums = a.sum(axis=-1, keepdims=True)
    if (sums <= 0).any():
        raise ProfilingError(f"{name}: a histogram has total mass 0")
    return a / sums

def _check_sigma(sigma: float) -> None:
    if not (isinstance(sigma, (int, float)) and 0.0 < sigma <= 1.0):
        raise ProfilingError(f"sigma: expected a JS-D threshold in (0, 1], got {sigma!r}")


# --------------------------------------------------------------------------------------------
# Jensen-Shannon divergence
# --------------------------------------------------------------------------------------------


def _smooth(h: np.ndarray, eps: float) -> np.ndarray:
    """Add ``eps`` to every bin and renormalise, so empty bins have a finite log."""
    s = h + eps
    return s / s.sum(axis=-1, keepdims=True)


def _entropy_bits(h: np.ndarray) -> np.ndarray:
    """Shannon entropy (base 2) along the last axis of strictly positive distributions."""
    return -(h * np.log2(h)).sum(axis=-1)


def js_divergence(p: np.ndarray, q: np.ndarray, eps: float = DEFAULT_JS_EPS) -> np.ndarray | float:
    """JS-D(p || q), base 2, in [0, 1]: symmetric, 0 for equal distributions.

    ``p`` and ``q`` are histograms along the last axis (normalised here after adding ``eps`` to
    every bin, so empty bins are safe) and broadcast against each other, e.g. (N, bins) vs
    (bins,). Returns a float for two 1-D inputs, else an array of the broadcast shape.
    """
    if eps <= 0:
        raise ProfilingError(f"eps: expected a positive smoothing constant, got {eps!r}")
    a = _smooth(_as_histograms(p, "p"), eps)
    b = _smooth(_as_histograms(q, "q"), eps)
    if a.shape[-1] != b.shape[-1]:
        raise ProfilingError(f"p has {a.shape[-1]} bins but q has {b.shape[-1]}")
    m = 0.5 * (a + b)
    kl_am = (a * np.log2(a / m)).sum(axis=-1)
    kl_bm = (b * np.log2(b / m)).sum(axis=-1)
    out = np.clip(0.5 * (kl_am + kl_bm), 0.0, 1.0)
    return float(out) if out.ndim == 0 else out


def js_divergence_matrix(P: np.ndarray, Q: np.ndarray, eps: float = DEFAULT_JS_EPS) -> np.ndarray:
    """Pairwise JS-D (base 2): (N, bins) x (C, bins) -> (N, C) float64.

    Uses JS = H(m) - (H(p) + H(q)) / 2. With numba (and enough work) a compiled kernel does it in
    one pass per row on every core, without the N x C x bins mixture array; otherwise numpy,
    chunked over N so the mixture never exceeds ~4 M terms at a time. Both give 0 exactly for
    equal rows and agree to ~1e-15.
    """
    if eps <= 0:
        raise ProfilingError(f"eps: expected a positive smoothing constant, got {eps!r}")
    a = _smooth(np.atleast_2d(_as_histograms(P, "P")), eps)
    b = _smooth(np.atleast_2d(_as_histograms(Q, "Q")), eps)
    if a.ndim != 2 or b.ndim != 2:
        raise ProfilingError(f"P and Q must be 2-D (N, bins) and (C, bins); got {a.shape} and {b.shape}")
    if a.shape[1] != b.shape[1]:
        raise ProfilingError(f"P has {a.shape[1]} bins but Q has {b.shape[1]}")
    kernel = _numba_js_kernel() if a.size * b.shape[0] >= _JS_KERNEL_MIN_TERMS else None
    if kernel is not None:
        return np.clip(_js_with_kernel(kernel, a, b), 0.0, 1.0)
    h_a = _entropy_bits(a)
    h_b = _entropy_bits(b)
    out = np.empty((a.shape[0], b.shape[0]), dtype=np.float64)
    step = max(1, _JS_CHUNK_ELEMENTS // max(1, b.shape[0] * b.shape[1]))
    for s in range(0, a.shape[0], step):
        m = 0.5 * (a[s : s + step, None, :] + b[None, :, :])
        out[s : s + step] = _entropy_bits(m) - 0.5 * (h_a[s : s + step, None] + h_b[None, :])
    return np.clip(out, 0.0, 1.0)


# Below this many N x C x bins terms numpy is as quick as starting the compiled kernel's threads.
_JS_KERNEL_MIN_TERMS = 2**16


def _js_rows_kernel(a, b, out, start, stop):  # pragma: no cover - compiled by numba
    """out[i, c] = H((a_i + b_c) / 2) - (H(a_i) + H(b_c)) / 2 for rows start..stop-1 of ``a``;
    every entropy summed in the same order, so equal rows give exactly 0."""
    bins = a.shape[1]
    h_b = np.empty(b.shape[0])
    for c in range(b.shape[0]):
        h = 0.0
        for k in range(bins):
            h -= b[c, k] * np.log2(b[c, k])
        h_b[c] = h
    for i in range(start, stop):
        h_a = 0.0
        for k in range(bins):
            h_a -= a[i, k] * np.log2(a[i, k])
        for c in range(b.shape[0]):
            h_m = 0.0
            for k in range(bins):
                m = 0.5 * (a[i, k] + b[c, k])
                h_m -= m * np.log2(m)
            out[i, c] = h_m - 0.5 * (h_a + h_b[c])


@functools.lru_cache(maxsize=1)
def _numba_js_kernel():
    """The compiled JS-D kernel (serial, releases the GIL), or None without numba."""
    try:
        import numba
    except ImportError:
        return None
    return numba.njit(nogil=True, cache=True)(_js_rows_kernel)


def _js_with_kernel(kernel, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The kernel over row blocks on one thread per core (it releases the GIL)."""
    n = a.shape[0]
    out = np.empty((n, b.shape[0]), dtype=np.float64)
    threads = max(1, min(torch.get_num_threads(), os.cpu_count() or 1, n))
    if threads == 1:
        kernel(a, b, out, 0, n)
        return out
    step = -(-n // threads)
    with ThreadPoolExecutor(threads, thread_name_prefix="js-d") as pool:
        for done in [pool.submit(kernel, a, b, out, s, min(n, s + step)) for s in range(0, n, step)]:
            done.result()
    return out


# --------------------------------------------------------------------------------------------
# Scene category profiles (Algorithm 1) and labelling
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ScpResult:
    """scp(c) from Algorithm 1: the profile, which training frames it averages, and why."""

    profile: np.ndarray  # (bins,) float64, sums to 1
    members: np.ndarray  # (k,) int64 training-frame indices averaged, ascending
    typical_frame: int
    fallback_used: bool  # fewer than min_members were within sigma: the nearest were used
    note: str


def _training_ds(ds_all: np.ndarray) -> np.ndarray:
    ds = np.asarray(ds_all)
    if ds.ndim != 2 or ds.shape[0] == 0:
        raise ProfilingError(f"ds_all: expected (N, bins) DS of the training frames, got shape {ds.shape}")
    return ds


def _check_typical_frame(typical_frame: object, n: int) -> None:
    if not isinstance(typical_frame, (int, np.integer)) or not 0 <= typical_frame < n:
        raise ProfilingError(f"typical_frame {typical_frame!r} is outside the training video (0..{n - 1})")


def scene_category_profile(
    ds_all: np.ndarray,
    typical_frame: int,
    sigma: float = DEFAULT_SIGMA,
    min_members: int = DEFAULT_MIN_MEMBERS,
    eps: float = DEFAULT_JS_EPS,
    divergences: np.ndarray | None = None,
) -> ScpResult:
    """Algorithm 1: scp(c) = mean of ds(p) over training frames p with JS(ds(q_c), ds(p)) < sigma.

    ``ds_all`` is DS of every training frame (N, bins); ``typical_frame`` is q_c. q_c itself
    always qualifies (JS = 0). When fewer than ``min_members`` frames qualify, the
    ``min_members`` frames of smallest JS-D (ties: lower frame first) are averaged instead and
    ``fallback_used`` / ``note`` say so. ``divergences``: JS(ds(q_c), ds(p)) for every p when
    the caller has them already (``build_profiles`` computes every category's in one pass).
    """
    _check_sigma(sigma)
    ds = _training_ds(ds_all)
    n = ds.shape[0]
    _check_typical_frame(typical_frame, n)
    if not isinstance(min_members, (int, np.integer)) or min_members < 1:
        raise ProfilingError(f"min_members: expected a positive integer, got {min_members!r}")
    if divergences is None:
        div = js_divergence_matrix(ds, ds[typical_frame : typical_frame + 1], eps)[:, 0]
    else:
        div = np.array(divergences, dtype=np.float64)
        if div.shape != (n,):
            raise ProfilingError(f"divergences: expected one JS-D per training frame ({n}), got shape {div.shape}")
    div[typical_frame] = 0.0  # exact, whatever the rounding of H(m) - H(p)
    members = np.flatnonzero(div < sigma)
    want = min(int(min_members), n)
    if members.size >= want:
        fallback = False
        note = f"{members.size} training frames within JS-D < {sigma:g} of frame {typical_frame}"
    else:
        fallback = True
        nearest = np.lexsort((np.arange(n), div))[:want]
        members = np.sort(nearest)
        note = (
            f"only {int((div < sigma).sum())} training frames within JS-D < {sigma:g} of frame "
            f"{typical_frame}; averaged the nearest {want} instead (largest JS-D {div[nearest].max():.3g})"
        )
    profile = np.asarray(ds[members], dtype=np.float64).mean(axis=0)
    profile /= profile.sum()
    return ScpResult(profile, members.astype(np.int64), int(typical_frame), fallback, note)


def choose_typical_frame(
    ds_all: np.ndarray,
    reference_labels: np.ndarray,
    category_index: int,
    max_candidates: int = DEFAULT_MAX_CANDIDATES,
    eps: float = DEFAULT_JS_EPS,
) -> tuple[int, str]:
    """A typical frame for a category the operator picked none for: (frame, note).

    The medoid DS (smallest mean JS-D to the others) among the category's reference frames;
    when there are more than ``max_candidates`` of them, among that many evenly spaced ones
    (deterministic; the pairwise JS is candidates^2 x bins). The note says it was automatic.
    """
    ds = np.asarray(ds_all)
    ref = np.asarray(reference_labels)
    if ds.ndim != 2 or ref.shape != (ds.shape[0],):
        raise ProfilingError(
            f"reference_labels: expected one label per DS row ({ds.shape[0] if ds.ndim == 2 else '?'}), got shape {ref.shape}"
        )
    if not isinstance(max_candidates, (int, np.integer)) or max_candidates < 1:
        raise ProfilingError(f"max_candidates: expected a positive integer, got {max_candidates!r}")
    frames = np.flatnonzero(ref == category_index)
    if frames.size == 0:
        raise ProfilingError(
            f"category {category_index} has no reference frames, so no typical frame can be chosen; pick one by hand"
        )
    if frames.size > max_candidates:
        frames = frames[np.unique(np.linspace(0, frames.size - 1, max_candidates).round().astype(np.int64))]
    pair = js_divergence_matrix(ds[frames], ds[frames], eps)
    np.fill_diagonal(pair, 0.0)
    mean_div = pair.sum(axis=1) / max(1, frames.size - 1)
    best = int(frames[int(np.argmin(mean_div))])  # argmin: first (lowest frame) on ties
    total = int((ref == category_index).sum())
    sampled = f" (evenly spaced subsample of {frames.size})" if frames.size < total else ""
    note = (
        f"chosen automatically: medoid DS of {total} reference frames of category "
        f"{category_index}{sampled}, mean JS-D {mean_div.min():.3g} to the others"
    )
    return best, note


@dataclass(frozen=True, eq=False)
class Profiles:
    """scp(c) of every category, row c of ``profiles`` (C, bins), with how each was built."""

    profiles: np.ndarray
    results: list[ScpResult]
    typical_frames: list[int]
    auto_chosen: list[bool]
    notes: list[str] = field(default_factory=list)


def build_profiles(
    ds_train: np.ndarray,
    typical_frames: Mapping[int, int | None],
    reference_labels: np.ndarray | None = None,
    sigma: float = DEFAULT_SIGMA,
    min_members: int = DEFAULT_MIN_MEMBERS,
    max_candidates: int = DEFAULT_MAX_CANDIDATES,
) -> Profiles:
    """scp(c) for categories 0..C-1 (the keys of ``typical_frames``, which must be exactly those).

    A category mapped to None gets its typical frame from ``choose_typical_frame`` over
    ``reference_labels`` (needed then). Notes combine the choice and Algorithm 1's note.
    """
    keys = sorted(typical_frames)
    if keys != list(range(len(keys))) or not keys:
        raise ProfilingError(f"typical_frames: expected keys 0..C-1 (category indices), got {keys}")
    n = _training_ds(ds_train).shape[0]
    chosen, auto, picks = [], [], []
    for c in keys:
        frame = typical_frames[c]
        pick_note = ""
        if frame is None:
            if reference_labels is None:
                raise ProfilingError(f"category {c} has no typical frame and no reference_labels to choose one from")
            frame, pick_note = choose_typical_frame(ds_train, reference_labels, c, max_candidates)
        _check_typical_frame(frame, n)
        chosen.append(int(frame))
        auto.append(bool(pick_note))
        picks.append(pick_note)
    _check_sigma(sigma)
    # Every category's JS-D to its typical frame in one pass over the training frames.
    divergences = js_divergence_matrix(ds_train, np.asarray(ds_train)[chosen])
    profiles, results, notes = [], [], []
    for c, frame, pick_note in zip(keys, chosen, picks):
        res = scene_category_profile(ds_train, frame, sigma, min_members, divergences=divergences[:, c])
        profiles.append(res.profile)
        results.append(res)
        notes.append(f"{pick_note}; {res.note}" if pick_note else res.note)
    return Profiles(np.stack(profiles), results, chosen, auto, notes)


def label_frames(
    ds_query: np.ndarray, profiles: Profiles | np.ndarray, eps: float = DEFAULT_JS_EPS
) -> tuple[np.ndarray, np.ndarray]:
    """c_q = argmin_c JS(ds(q), scp(c)): (labels (N,) int64, divergences (N, C) float64).

    The divergences are kept as confidence (small = close match). Ties go to the lower index.
    """
    scp = profiles.profiles if isinstance(profiles, Profiles) else np.asarray(profiles)
    ds = np.asarray(ds_query)
    if ds.ndim != 2:
        raise ProfilingError(f"ds_query: expected (N, bins) DS, got shape {ds.shape}")
    if ds.shape[0] == 0:
        return np.zeros(0, dtype=np.int64), np.zeros((0, np.atleast_2d(scp).shape[0]))
    div = js_divergence_matrix(ds, scp, eps)
    return np.argmin(div, axis=1).astype(np.int64), div


# --------------------------------------------------------------------------------------------
# Category similarity S~ and the k-NN anchor-window labeller
# --------------------------------------------------------------------------------------------


def category_similarity_matrix(z: np.ndarray | torch.Tensor, labels: np.ndarray, n_categories: int) -> np.ndarray:
    """S~(c1, c2) = mean over p in c1, q in c2 of z_p . z_q (paper fig. 5c): (C, C) float64.

    Exact and O(N D): by bilinearity the mean of all pairwise dot products equals the dot
    product of the two group means (pairs p == q are included, as in the paper's sum).
    Labels < 0 (no reference) are ignored; a category with no frames gives NaN row and column.
    """
    e = as_embeddings(z, "z").numpy().astype(np.float64)
    lab = np.asarray(labels)
    if lab.shape != (e.shape[0],):
        raise ProfilingError(f"labels: expected one label per embedding ({e.shape[0]}), got shape {lab.shape}")
    if not isinstance(n_categories, (int, np.integer)) or n_categories < 1:
        raise ProfilingError(f"n_categories: expected a positive integer, got {n_categories!r}")
    if (lab >= n_categories).any():
        raise ProfilingError(f"labels: a label is >= n_categories ({n_categories})")
    keep = lab >= 0
    sums = np.zeros((n_categories, e.shape[1]))
    np.add.at(sums, lab[keep], e[keep])
    counts = np.bincount(lab[keep], minlength=n_categories).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        means = sums / counts[:, None]  # empty group: 0/0 = NaN, propagates to its row/column
    return means @ means.T


def anchor_window_frames(
    anchor_frames: Sequence[int], anchor_labels: Sequence[int], delta: int, n_frames: int
) -> tuple[np.ndarray, np.ndarray]:
    """Frames [k_i, k_i + delta] of every anchor (cut at the next anchor and the video end).

    Returns (frames (M,) int64, labels (M,) int64): the training set of ``knn_window_labels``.
    """
    if len(anchor_frames) != len(anchor_labels):
        raise ProfilingError(f"{len(anchor_frames)} anchor frames but {len(anchor_labels)} labels")
    if delta < 0:
        raise ProfilingError(f"delta: expected >= 0 frames, got {delta}")
    order = np.argsort(np.asarray(anchor_frames, dtype=np.int64), kind="stable")
    ks = np.asarray(anchor_frames, dtype=np.int64)[order]
    ls = np.asarray(anchor_labels, dtype=np.int64)[order]
    if ks.size and (ks[0] < 0 or ks[-1] >= n_frames):
        raise ProfilingError(f"anchor frames must lie in 0..{n_frames - 1}")
    frames, labels = [], []
    for (start, stop), lab in zip(window_bounds(ks.tolist(), n_frames, delta), ls):
        frames.append(np.arange(start, stop + 1))
        labels.append(np.full(stop - start + 1, lab))
    if not frames:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(frames).astype(np.int64), np.concatenate(labels).astype(np.int64)


def knn_window_labels(
    query_z: np.ndarray | torch.Tensor,
    train_z: np.ndarray | torch.Tensor,
    window_frames: np.ndarray,
    window_labels: np.ndarray,
    k: int = 5,
    chunk: int = 4096,
) -> tuple[np.ndarray, np.ndarray]:
    """Label each query by a vote of its ``k`` most similar anchor-window frames.

    ``window_frames`` index ``train_z`` (e.g. from ``anchor_window_frames``), ``window_labels``
    are their labels. Ties in the vote go to the label with the larger summed similarity, then
    the lower label. Returns (labels (N,) int64, vote share of the winner (N,) float32).
    """
    q = as_embeddings(query_z, "query_z")
    p = as_embeddings(train_z, "train_z")
    wf = np.asarray(window_frames, dtype=np.int64)
    wl = np.asarray(window_labels, dtype=np.int64)
    if wf.ndim != 1 or wf.shape != wl.shape or wf.size == 0:
        raise ProfilingError(f"window_frames/window_labels: expected two equal non-empty 1-D arrays, got {wf.shape} and {wl.shape}")
    if wf.min() < 0 or wf.max() >= p.shape[0]:
        raise ProfilingError(f"window_frames must index train_z (0..{p.shape[0] - 1})")
    if wl.min() < 0:
        raise ProfilingError("window_labels must be category indices >= 0")
    if not isinstance(k, (int, np.integer)) or not 1 <= k <= wf.size:
        raise ProfilingError(f"k: expected 1..{wf.size} (the number of window frames), got {k!r}")
    if q.shape[1] != p.shape[1]:
        raise ProfilingError(f"query_z has dimension {q.shape[1]} but train_z has {p.shape[1]}")
    n_cat = int(wl.max()) + 1
    w = p[torch.from_numpy(wf)]
    w_lab = torch.from_numpy(wl)
    labels = np.empty(q.shape[0], dtype=np.int64)
    share = np.empty(q.shape[0], dtype=np.float32)
    for s in range(0, q.shape[0], chunk):
        sims = q[s : s + chunk] @ w.T
        top_sim, top_idx = torch.topk(sims, k, dim=1)
        top_lab = w_lab[top_idx]
        votes = torch.zeros((sims.shape[0], n_cat), dtype=torch.float64)
        votes.scatter_add_(1, top_lab, torch.ones_like(top_sim, dtype=torch.float64))
        sim_sum = torch.zeros_like(votes).scatter_add_(1, top_lab, top_sim.to(torch.float64))
        # votes differ by >= 1; summed similarity spans < 2k: weighting votes by 2k+1 ranks them first
        best = torch.argmax(votes * (2 * k + 1) + sim_sum, dim=1)
        labels[s : s + chunk] = best.numpy()
        share[s : s + chunk] = (votes.gather(1, best[:, None])[:, 0] / k).numpy()
    return labels, share


# --------------------------------------------------------------------------------------------
# Beyond the paper: the nearest-centroid rule and temporal smoothing
# --------------------------------------------------------------------------------------------


def class_centroids(
    z: np.ndarray | torch.Tensor,
    labels: np.ndarray,
    n_categories: int,
    fallback_frames: Mapping[int, int | None] | None = None,
) -> np.ndarray:
    """The unit-length mean embedding of each reference group: (C, D) float64.

    The direction S~'s diagonal measures (S~(c, c) = |mean_c|^2). Labels < 0 are ignored. A
    category without reference frames (e.g. one with a typical frame but no anchor yet) takes
    the embedding of its ``fallback_frames`` entry; without one it is an error.
    """
    e = as_embeddings(z, "z").numpy().astype(np.float64)
    lab = np.asarray(labels)
    if lab.shape != (e.shape[0],):
        raise ProfilingError(f"labels: expected one label per embedding ({e.shape[0]}), got shape {lab.shape}")
    keep = (lab >= 0) & (lab < n_categories)
    counts = np.bincount(lab[keep], minlength=n_categories)
    sums = np.zeros((n_categories, e.shape[1]))
    np.add.at(sums, lab[keep], e[keep])
    missing = []
    for c in np.flatnonzero(counts == 0):
        frame = (fallback_frames or {}).get(int(c))
        if frame is None or not 0 <= frame < e.shape[0]:
            missing.append(int(c))
        else:
            sums[c] = e[frame]
    if missing:
        raise ProfilingError(f"categories {missing} have no reference frames and no typical frame: no centroid to label by")
    norms = np.linalg.norm(sums, axis=1, keepdims=True)
    if (norms < 1e-12).any():
        raise ProfilingError("a category's embeddings cancel out (zero mean): its centroid has no direction")
    return sums / norms


def centroid_distances(z: np.ndarray | torch.Tensor, centroids: np.ndarray) -> np.ndarray:
    """(1 - cos(z_q, centroid_c)) / 2 for every query and category: (N, C) float64 in [0, 1].

    Like a JS divergence, 0 is a perfect match and smaller is closer, so both rules store and
    show their per-category scores the same way.
    """
    e = as_embeddings(z, "z").numpy().astype(np.float64)
    m = np.asarray(centroids, dtype=np.float64)
    if m.ndim != 2 or m.shape[1] != e.shape[1]:
        raise ProfilingError(f"centroids: expected (C, {e.shape[1]}), got shape {m.shape}")
    return np.clip((1.0 - e @ m.T) / 2.0, 0.0, 1.0)


def fit_centroid_calibration(z: np.ndarray | torch.Tensor, labels: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    """The calibrated rule's (C + 1,) float64 ``[beta, b_0 .. b_{C-1}]``: p(c | z) =
    softmax_c(beta * cos(z, centroid_c) + b_c), fitted by maximum likelihood on the frames whose
    label is >= 0 (L-BFGS in float64 from beta = 10, b = 0; deterministic).

    The biases learn how often each category wins where the cosines are close, which the nearest
    centroid treats alike for every category.
    """
    e = as_embeddings(z, "z").numpy().astype(np.float64)
    m = np.asarray(centroids, dtype=np.float64)
    lab = np.asarray(labels)
    if m.ndim != 2 or m.shape[1] != e.shape[1] or lab.shape != (e.shape[0],):
        raise ProfilingError(f"calibration: expected (C, {e.shape[1]}) centroids and {e.shape[0]} labels, "
                             f"got {m.shape} and {lab.shape}")
    keep = (lab >= 0) & (lab < m.shape[0])
    if not keep.any():
        raise ProfilingError("calibration: no frame has a reference label to fit on")
    x = torch.from_numpy(e[keep] @ m.T)
    y = torch.from_numpy(lab[keep].astype(np.int64))
    params = torch.zeros(m.shape[0] + 1, dtype=torch.float64)
    params[0] = 10.0
    params.requires_grad_(True)
    opt = torch.optim.LBFGS([params], max_iter=500, tolerance_grad=1e-10, tolerance_change=1e-12,
                            line_search_fn="strong_wolfe")

    def loss() -> torch.Tensor:
        opt.zero_grad()
        value = torch.nn.functional.cross_entropy(params[0] * x + params[1:], y)
        value.backward()
        return value

    opt.step(loss)
    return params.detach().numpy().copy()


def calibrated_scores(z: np.ndarray | torch.Tensor, centroids: np.ndarray, calibration: np.ndarray) -> np.ndarray:
    """1 - p(c | z) for every query and category: (N, C) float64 in [0, 1], with ``calibration``
    from ``fit_centroid_calibration`` (lower = closer, as the other rules' scores)."""
    e = as_embeddings(z, "z").numpy().astype(np.float64)
    m = np.asarray(centroids, dtype=np.float64)
    params = np.asarray(calibration, dtype=np.float64)
    if m.ndim != 2 or m.shape[1] != e.shape[1] or params.shape != (m.shape[0] + 1,):
        raise ProfilingError(f"calibrated rule: expected (C, {e.shape[1]}) centroids and C + 1 calibration numbers, "
                             f"got {m.shape} and {params.shape}")
    logits = params[0] * (e @ m.T) + params[1:]
    logits -= logits.max(axis=1, keepdims=True)
    p = np.exp(logits)
    return 1.0 - p / p.sum(axis=1, keepdims=True)


def frame_scores(
    rule: str,
    z: np.ndarray | torch.Tensor,
    *,
    train_z: np.ndarray | torch.Tensor | UnitEmbeddings | None = None,
    profiles: np.ndarray | None = None,
    bins: int = DEFAULT_BINS,
    centroids: np.ndarray | None = None,
    calibration: np.ndarray | None = None,
) -> np.ndarray:
    """Per-frame, per-category scores (N, C), lower = closer, under ``rule`` (see RULES).

    ``ds_scp`` needs ``train_z``, ``profiles`` (the SCPs) and ``bins``: JS(ds(q), scp(c)).
    ``centroid`` needs ``centroids``: (1 - cos(z_q, centroid_c)) / 2.
    ``calibrated`` needs ``centroids`` and ``calibration``: 1 - p(c | z) (``calibrated_scores``).
    """
    if rule == "centroid":
        if centroids is None:
            raise ProfilingError("the centroid rule needs the run's class centroids")
        return centroid_distances(z, centroids)
    if rule == "calibrated":
        if centroids is None or calibration is None:
            raise ProfilingError("the calibrated rule needs the run's class centroids and their calibration")
        return calibrated_scores(z, centroids, calibration)
    if rule == "ds_scp":
        if train_z is None or profiles is None:
            raise ProfilingError("the ds_scp rule needs the training embeddings and the SCPs")
        return js_divergence_matrix(ds_histograms(z, train_z, bins=bins), np.asarray(profiles))
    raise ProfilingError(f"rule {rule!r}: expected one of {', '.join(RULES)}")


def smooth_over_time(scores: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average of per-frame scores (N, C) over ``window`` frames (odd; 1 = none).

    The ends repeat the first and last frame, so every output averages exactly ``window``
    values. The window's rows are added in order (not through a running cumulative sum), so
    :class:`StreamSmoother`, which sees one frame at a time, gets bit-identical results.
    """
    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 2:
        raise ProfilingError(f"scores: expected (N, C), got shape {s.shape}")
    _check_window(window)
    if window == 1 or s.shape[0] == 0:
        return s.copy()
    half = window // 2
    padded = np.concatenate([np.repeat(s[:1], half, 0), s, np.repeat(s[-1:], half, 0)])
    n = s.shape[0]
    total = padded[0:n].copy()
    for k in range(1, window):
        total += padded[k : k + n]
    return total / window


def labels_from_scores(scores: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """argmin over categories of the scores smoothed over ``window`` frames: (labels, smoothed scores)."""
    smoothed = smooth_over_time(scores, window)
    return np.argmin(smoothed, axis=1).astype(np.int64), smoothed


def _check_window(window: int) -> None:
    if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 1 or window % 2 == 0:
        raise ProfilingError(f"window: expected an odd number of frames >= 1, got {window!r}")


def smoothing_window(seconds: float, fps: float) -> int:
    """The odd frame count closest to ``seconds`` of video at ``fps`` (1, no smoothing, for 0)."""
    if not seconds >= 0 or not fps > 0:
        raise ProfilingError(f"smoothing needs seconds >= 0 and fps > 0, got {seconds!r} s at {fps!r} fps")
    return 2 * int(round(seconds * fps / 2)) + 1 if seconds > 0 else 1


class StreamSmoother:
    """:func:`smooth_over_time` one frame at a time, for online labelling.

    ``push(scores)`` takes frame t's (C,) scores and returns the smoothed scores of frame
    t - window // 2 once they are known (None before); ``finish()`` returns the rest, with the
    last frame repeated as the offline version does. So a label arrives window // 2 frames
    after its frame, and the labels equal the offline ones exactly.
    """

    def __init__(self, window: int):
        _check_window(window)
        self.window = window
        self._rows: deque[np.ndarray] = deque(maxlen=window)  # the padded stream's last `window` rows
        self._pending = 0  # frames pushed whose smoothed scores are not out yet

    def _emit(self) -> np.ndarray:
        rows = iter(self._rows)
        total = next(rows).copy()
        for row in rows:
            total += row
        self._pending -= 1
        return total / self.window

    def push(self, scores: np.ndarray) -> np.ndarray | None:
        """Add one frame's scores; the smoothed scores of the frame window // 2 back, if due."""
        row = np.asarray(scores, dtype=np.float64)
        if not self._rows:
            self._rows.extend([row] * (self.window // 2))  # the front padding repeats the first frame
        self._rows.append(row)
        self._pending += 1
        return self._emit() if len(self._rows) == self.window else None

    def finish(self) -> list[np.ndarray]:
        """The smoothed scores of the frames still due, in order (the end repeats the last frame)."""
        out = []
        while self._pending > 0:
            self._rows.append(self._rows[-1])
            if len(self._rows) == self.window:
                out.append(self._emit())
        return out
