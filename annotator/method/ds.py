"""DS(q): the distribution of similarities of a frame to every training frame (paper Sec. III-D.1).

``ds_histograms`` is the histogram of sim(q, p) = z_q . z_p over every frame p of the *training*
video, ``bins`` equal bins on [-1, 1], normalised to sum 1, for L2-normalised embeddings (N, D).
Bin of a similarity ``s``: ``floor((s + 1) * bins / 2)`` evaluated exactly (float64 of the
float32 ``s``), clipped to [0, bins - 1]. So a value exactly on an inner edge goes to the bin on
its right, 1.0 (and a self-similarity a hair above it) to the last bin, -1.0 and below to the
first. This equals ``np.histogram(s, np.linspace(-1, 1, bins + 1))`` except for values within a
float ulp of an edge, where np.histogram's rounded edges decide differently.

The kernel fuses the similarity matmul with the binning (numba, per-thread tiles) so it costs
little more than the matmul itself; ``labelling.py`` turns these histograms into labels.
"""

from __future__ import annotations

import contextlib
import functools
import queue
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch

from ..core.errors import ScenemarkError

DEFAULT_BINS = 50

# CPU path (numba): each worker thread computes a small similarity tile with a single-threaded
# torch.mm and bins it at once, while the tile is still in its core's L2 cache (128 x 2,048 x 4
# bytes = 1 MiB). Measured at 8,192 x 25,000 against the bare pooled matmul: these fused tiles
# 1.29-1.58x; big tiles alternating torch's pooled matmul with a numba-parallel binning pass
# 1.70-1.84x (the similarities make a round trip through DRAM, and at every switch the idle
# OpenMP pool, torch's or numba's, spins for milliseconds on the cores the other one needs).
_FUSED_TILE_ROWS = 128
_FUSED_TILE_COLS = 2048
# Torch path (no numba, or a GPU): tiles of about this many bytes of float32 similarities. It
# needs ~5 bytes of temporaries per similarity byte (float64 copy, int64 indices), so peak
# extra memory stays far under 1 GiB at any video length.
_TORCH_TILE_BYTES = 32 * 2**20
_MIN_TILE_ROWS = 64
_NORM_TOLERANCE = 1e-2

MATMUL_DTYPES = ("float32", "bfloat16")
BACKENDS = ("auto", "numba", "torch")


class ProfilingError(ScenemarkError, ValueError):
    """Bad input to a profiling function (shape, range, an impossible request)."""


# --------------------------------------------------------------------------------------------
# Input checks
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class UnitEmbeddings:
    """Embeddings already checked by :func:`unit_embeddings`: passed to ``ds_histograms`` again and
    again (online labelling, one frame at a time), they are not re-checked on every call."""

    tensor: torch.Tensor


def unit_embeddings(z: np.ndarray | torch.Tensor, name: str = "train_z") -> UnitEmbeddings:
    """Check ``z`` once (2-D, finite, unit rows) and keep it as an (N, D) float32 CPU tensor."""
    return UnitEmbeddings(as_embeddings(z, name))


def as_embeddings(z: np.ndarray | torch.Tensor | UnitEmbeddings, name: str) -> torch.Tensor:
    """(N, D) float32 CPU tensor sharing memory with ``z`` where possible; checks unit norms."""
    if isinstance(z, UnitEmbeddings):
        return z.tensor
    if not isinstance(z, torch.Tensor):
        a = np.asarray(z)
        # A read-only array (e.g. a memory-mapped embeddings file) is copied: torch may not share it.
        t = torch.from_numpy(a if a.flags.writeable else a.copy()) if a.dtype != object else torch.as_tensor(a)
    else:
        t = z
    if t.ndim != 2:
        raise ProfilingError(f"{name}: expected an (N, D) array of embeddings, got shape {tuple(t.shape)}")
    if t.shape[1] == 0:
        raise ProfilingError(f"{name}: embeddings have dimension 0")
    t = t.detach().to(device="cpu", dtype=torch.float32).contiguous()
    if t.shape[0]:
        a = t.numpy()  # numpy's checks here are ~10x faster than torch.isfinite(...).all()
        if not np.isfinite(a).all():
            raise ProfilingError(f"{name}: embeddings contain NaN or infinity")
        worst = float(np.abs(np.sqrt(np.einsum("ij,ij->i", a, a)) - 1.0).max())
        if worst > _NORM_TOLERANCE:
            raise ProfilingError(
                f"{name}: embeddings must be L2-normalised (cosine similarity); "
                f"a row norm is off from 1 by {worst:.3g}"
            )
    return t



def _check_bins(bins: int) -> None:
    if not isinstance(bins, (int, np.integer)) or not 1 <= bins <= 255:
        raise ProfilingError(f"bins: expected an integer in 1..255, got {bins!r}")


# --------------------------------------------------------------------------------------------
# DS histograms
# --------------------------------------------------------------------------------------------


def _bin_counts_kernel(sims, bins, sub_counts):  # pragma: no cover - compiled by numba
    """Add the histogram of each row of ``sims`` (float32, rows x m) to ``sub_counts`` (int32,
    rows x 4 x bins: four interleaved sub-histograms, summed by the caller at the end).

    Per row, a vectorised pass first computes the uint8 bin of every value (in float64, so
    exactly floor((s + 1) * bins / 2), clipped). Counting is then scalar, a load and an
    increment a value, and is what costs; value j goes to sub-histogram j % 4, which breaks
    the store-to-load dependency when neighbours share a bin (0.63 vs 1.12 ns a value when
    half the values share one). Measured 0.55 ns a value on an L2-resident tile, single thread.
    """
    n, m = sims.shape
    half = bins * 0.5
    top = bins - 1.0
    m4 = m - m % 4
    idx = np.empty(m, np.uint8)
    for i in range(n):
        row = sims[i]
        for j in range(m):
            idx[j] = np.uint8(min(max((np.float64(row[j]) + 1.0) * half, 0.0), top))
        h = sub_counts[i]
        for j in range(0, m4, 4):
            h[0, idx[j]] += 1
            h[1, idx[j + 1]] += 1
            h[2, idx[j + 2]] += 1
            h[3, idx[j + 3]] += 1
        for j in range(m4, m):
            h[0, idx[j]] += 1


def _bin_counts_shared_kernel(sims, bins, sub_counts, col_counts, first_both, idx):  # pragma: no cover - numba
    """``_bin_counts_kernel`` for a tile of the self-similarity block (queries == training
    frames): every value also counts for its column's frame, in ``col_counts`` (int32,
    cols x bins), except the first ``first_both`` columns, which lie in the tile's diagonal
    square (computed in full, so both orders of such a pair are already rows). ``idx`` is a
    uint8 scratch tile at least the shape of ``sims``.

    The bin index is computed once and counted twice, so a pair (i, j) costs one matmul
    element instead of two. Columns are counted after the rows, four columns at a time down
    the tile: four independent histograms, so consecutive increments never wait on each
    other (on a tile binned repeatedly, 1.1-1.15 vs 1.3-1.7 ns a value when each value's
    column is counted as its row is done).
    """
    n, m = sims.shape
    half = bins * 0.5
    top = bins - 1.0
    m4 = m - m % 4
    for i in range(n):
        row = sims[i]
        r = idx[i]
        for j in range(m):
            r[j] = np.uint8(min(max((np.float64(row[j]) + 1.0) * half, 0.0), top))
        h = sub_counts[i]
        for j in range(0, m4, 4):
            h[0, r[j]] += 1
            h[1, r[j + 1]] += 1
            h[2, r[j + 2]] += 1
            h[3, r[j + 3]] += 1
        for j in range(m4, m):
            h[0, r[j]] += 1
    j = first_both
    while j + 4 <= m:
        c0, c1, c2, c3 = col_counts[j], col_counts[j + 1], col_counts[j + 2], col_counts[j + 3]
        for i in range(n):
            c0[idx[i, j]] += 1
            c1[idx[i, j + 1]] += 1
            c2[idx[i, j + 2]] += 1
            c3[idx[i, j + 3]] += 1
        j += 4
    while j < m:
        c0 = col_counts[j]
        for i in range(n):
            c0[idx[i, j]] += 1
        j += 1


@functools.cache
def _numba_bin_counts():
    """The compiled binning kernel (serial, releases the GIL), or None without numba."""
    try:
        import numba
    except ImportError:
        return None
    return numba.njit(nogil=True, cache=True)(_bin_counts_kernel)


@functools.cache
def _numba_bin_counts_shared():
    """The compiled self-similarity binning kernel, or None without numba."""
    try:
        import numba
    except ImportError:
        return None
    return numba.njit(nogil=True, cache=True)(_bin_counts_shared_kernel)


def numba_available() -> bool:
    """Whether the fast compiled binning pass (numba) can be used."""
    return _numba_bin_counts() is not None


def _torch_bin_counts(sims: torch.Tensor, bins: int, out: torch.Tensor) -> None:
    """Portable (CPU or GPU) version of ``_bin_counts_kernel`` with the same bins, via bincount."""
    rows = sims.shape[0]
    idx = (sims.to(torch.float64) + 1.0).mul_(bins * 0.5).clamp_(0.0, bins - 1.0).to(torch.int64)
    idx += (torch.arange(rows, device=sims.device) * bins)[:, None]
    out += torch.bincount(idx.view(-1), minlength=rows * bins).view(rows, bins)


def _tile_shape(n_query: int, n_train: int, chunk: int | None, tile_bytes: int) -> tuple[int, int]:
    """(query rows, training columns) of one float32 similarity tile within ``tile_bytes``."""
    elements = tile_bytes // 4
    cols = n_train if n_train * _MIN_TILE_ROWS <= elements else max(1, elements // _MIN_TILE_ROWS)
    rows = chunk if chunk is not None else max(1, elements // max(cols, 1))
    return max(1, min(rows, max(n_query, 1))), max(1, cols)


@contextlib.contextmanager
def _torch_threads(n: int):
    """Run the block with torch's intra-op threads set to ``n`` (process-wide), then restore."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _shared_prefix_rows(q: torch.Tensor, p: torch.Tensor) -> int:
    """len(p) when the first queries are exactly the training frames (DS of the training video
    itself, ``ds_histograms(z, z)`` or ``(z, z[:n])``), else 0. A bitwise check: ~1 ms."""
    n_train = p.shape[0]
    if q.shape[0] < n_train:
        return 0
    return n_train if torch.equal(q[:n_train], p) else 0


def _fused_work_items(n_query: int, rows: int, shared: int) -> list[tuple[int, int, bool]]:
    """(first row, end row, in the shared block) of every query block, most work first: the
    blocks past the shared part (all training frames each), then the shared blocks by row
    (block r0 computes only training frames >= r0: a triangle). Workers take them in turn."""
    items = [(r0, min(r0 + rows, n_query), False) for r0 in range(shared, n_query, rows)]
    items += [(r0, min(r0 + rows, shared), True) for r0 in range(0, shared, rows)]
    return items


def _ds_counts_fused(q: torch.Tensor, p: torch.Tensor, bins: int, rows: int, cols: int, mm_dtype) -> np.ndarray:
    """(Nq, bins) int64 counts on the CPU: one worker thread per torch thread, each taking the
    next block of ``rows`` queries and, per ``cols`` training frames, a single-threaded
    torch.mm into its own small tile followed by the numba kernel on that tile (both release
    the GIL). torch's own pool stays idle meanwhile (its thread count is 1 for the duration,
    process-wide), so no pool spins against the workers.

    When the first queries are the training frames themselves, their block of the similarity
    matrix is symmetric: only its upper triangle is computed, each value counted for its row
    and (in a per-worker array, so workers never write the same counts) for its column.
    That is 2/3 of the matmul at the paper's 36,924 x 25,000, and the common offline case.
    """
    kernel = _numba_bin_counts()
    shared_kernel = _numba_bin_counts_shared()
    n_query, n_train = q.shape[0], p.shape[0]
    workers = max(1, torch.get_num_threads())
    shared = _shared_prefix_rows(q, p)
    sub_counts = np.zeros((n_query, 4, bins), dtype=np.int32)
    col_counts = [np.zeros((shared, bins), dtype=np.int32) for _ in range(workers)]
    items = _fused_work_items(n_query, rows, shared)
    todo: queue.SimpleQueue = queue.SimpleQueue()  # taken in turn: the blocks' work is uneven
    for item in items:
        todo.put(item)
    p_mm = p.to(mm_dtype)

    def work(worker: int) -> None:
        tile = torch.empty((rows, cols), dtype=torch.float32)
        staged = torch.empty((rows, cols), dtype=mm_dtype) if mm_dtype != torch.float32 else tile
        cols_seen = col_counts[worker]
        idx_scratch = np.empty((rows, cols), dtype=np.uint8)
        while True:
            try:
                r0, r1, in_shared = todo.get_nowait()
            except queue.Empty:
                return
            q_blk = q[r0:r1].to(mm_dtype)
            for c0 in range(r0 if in_shared else 0, n_train, cols):
                c1 = min(c0 + cols, n_train)
                s_out = staged[: r1 - r0, : c1 - c0]
                torch.mm(q_blk, p_mm[c0:c1].T, out=s_out)
                s = tile[: r1 - r0, : c1 - c0]
                if s_out is not s:
                    s.copy_(s_out)
                a = np.ascontiguousarray(s.numpy())
                if in_shared:
                    first_both = min(max(r1 - c0, 0), c1 - c0)
                    shared_kernel(a, bins, sub_counts[r0:r1], cols_seen[c0:c1], first_both, idx_scratch)
                else:
                    kernel(a, bins, sub_counts[r0:r1])

    with _torch_threads(1):
        if workers == 1 or len(items) == 1:
            work(0)
        else:
            with ThreadPoolExecutor(workers, thread_name_prefix="ds") as pool:
                list(pool.map(work, range(workers)))  # list(): re-raise a worker's exception
    counts = sub_counts.sum(axis=1, dtype=np.int64)
    for c in col_counts:
        counts[:shared] += c
    return counts


def _ds_counts_torch(q: torch.Tensor, p: torch.Tensor, bins: int, chunk: int | None, dev, mm_dtype) -> np.ndarray:
    """(Nq, bins) int64 counts with torch only (CPU without numba, or a GPU)."""
    n_query, n_train = q.shape[0], p.shape[0]
    rows, cols = _tile_shape(n_query, n_train, chunk, _TORCH_TILE_BYTES)
    p_dev = p.to(dev, mm_dtype)
    counts = torch.zeros((n_query, bins), dtype=torch.int64, device=dev)
    for r0 in range(0, n_query, rows):
        r1 = min(r0 + rows, n_query)
        q_tile = q[r0:r1].to(dev, mm_dtype)
        for c0 in range(0, n_train, cols):
            c1 = min(c0 + cols, n_train)
            sims = torch.mm(q_tile, p_dev[c0:c1].T).to(torch.float32)
            _torch_bin_counts(sims, bins, counts[r0:r1])
    return counts.cpu().numpy()


def ds_histograms(
    query_z: np.ndarray | torch.Tensor | UnitEmbeddings,
    train_z: np.ndarray | torch.Tensor | UnitEmbeddings,
    bins: int = DEFAULT_BINS,
    chunk: int | None = None,
    device: str | torch.device | None = None,
    *,
    matmul_dtype: str = "float32",
    backend: str = "auto",
) -> np.ndarray:
    """DS(q) for every query: (Nq, bins) float32, each row the normalised histogram of sim(q, p).

    ``train_z`` are the training video's frames (for the training video itself pass the same
    array twice). Similarities are computed in tiles, never a Python loop per frame, so memory
    stays bounded for any video length: on the CPU with numba, ``chunk`` query rows (default
    128) x 2,048 training frames per worker thread, binned while in cache; on the torch path,
    ``chunk`` rows (default: as many as fit 32 MiB) x all (or as many as fit) training frames.
    When the queries begin with the training frames themselves (``ds_histograms(z, z)``, or
    the whole video against its first part), the numba path computes that symmetric block's
    similarities once per pair (its upper triangle) and counts each for both frames; the
    result is the same (but for a value within a float ulp of an edge, as above).
    ``device``: None/"cpu" computes on the CPU; a CUDA device computes there (torch binning).
    ``matmul_dtype``: "float32" (default, exact) or "bfloat16" (faster on AMX CPUs, but rounds
    the similarities to bf16 and so moves some histogram mass to neighbouring bins; see the
    bench). ``backend``: "auto" (numba on the CPU when installed, else torch), "numba", "torch".
    Either argument may be :class:`UnitEmbeddings`, checked once beforehand.
    """
    _check_bins(bins)
    if chunk is not None and (not isinstance(chunk, (int, np.integer)) or chunk < 1):
        raise ProfilingError(f"chunk: expected a positive number of query rows, got {chunk!r}")
    if matmul_dtype not in MATMUL_DTYPES:
        raise ProfilingError(f"matmul_dtype: expected one of {MATMUL_DTYPES}, got {matmul_dtype!r}")
    if backend not in BACKENDS:
        raise ProfilingError(f"backend: expected one of {BACKENDS}, got {backend!r}")
    q = as_embeddings(query_z, "query_z")
    p = as_embeddings(train_z, "train_z")
    if q.shape[1] != p.shape[1]:
        raise ProfilingError(
            f"query_z has dimension {q.shape[1]} but train_z has {p.shape[1]}; expected the same encoder"
        )
    n_query, n_train = q.shape[0], p.shape[0]
    if n_train == 0:
        raise ProfilingError("train_z: the training video has no frames; DS needs at least one")
    dev = torch.device(device) if device is not None else torch.device("cpu")
    kernel = _numba_bin_counts() if dev.type == "cpu" and backend != "torch" else None
    if backend == "numba" and kernel is None:
        raise ProfilingError("backend 'numba' needs numba installed and a CPU device")
    mm_dtype = torch.float32 if matmul_dtype == "float32" else torch.bfloat16

    if kernel is not None:
        rows = chunk if chunk is not None else _FUSED_TILE_ROWS
        counts = _ds_counts_fused(q, p, bins, min(rows, max(n_query, 1)), min(_FUSED_TILE_COLS, n_train), mm_dtype)
    else:
        counts = _ds_counts_torch(q, p, bins, chunk, dev, mm_dtype)
    return (counts / float(n_train)).astype(np.float32)


