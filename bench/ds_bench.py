"""Benchmark DS + SCP + labels against the bare similarity matmul and a per-frame loop.

Paper scale by default: 36,924 query frames x 25,000 training frames, D = 128, 50 bins, seeded
random unit vectors. As in the paper's offline case, the training frames are the first 25,000
query frames (part I of the video), so their DS rows give the profiles.

Timings are medians of interleaved repetitions (floor, full, new video, floor, ...) so that
noise from other processes hits all alike; the targets are ratios measured in this one process:
full DS+SCP+labels <= 1.5 x the floor, >= 5 x faster than the per-frame np.histogram loop
(one matvec and one np.histogram a frame, extrapolated from a subset; also reported: the
loop's np.histogram calls alone plus the floor), peak extra memory < 1 GiB.

Also timed, beside the target: the same work for a *new* video, whose frames share none with
the training video (``ds_histograms`` then cannot use the symmetry of the training video's own
block and computes every similarity). The bf16 variant's effect is measured on these random
vectors and, with ``--real DIR``, on real embeddings: a data folder kept by
``bench/quality.py --keep DIR`` (its latest finished run: fp32 vs bf16 DS, labels and JS-D of
every video the run embedded, profiles from each variant's own DS of the training video).

    python bench/ds_bench.py                      # table
    python bench/ds_bench.py --json               # one JSON object
    python bench/ds_bench.py --real /tmp/q1       # plus bf16 vs fp32 on real embeddings
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import threading
import time
import tracemalloc
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from annotator.method import labelling
from annotator.method.ds import DEFAULT_BINS, MATMUL_DTYPES, ds_histograms, numba_available
from annotator.core.machine import cpu_description, machine_line

RSS_PAGE = 4096
FLOOR_CHUNK_ROWS = 512  # 51 MB of fp32 similarities per chunk at 25,000 training frames


def unit_vectors(n: int, dim: int, rng: np.random.Generator) -> np.ndarray:
    """n random float32 unit vectors of dimension dim."""
    x = rng.standard_normal((n, dim)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def toy_reference_labels(n: int, n_categories: int, rng: np.random.Generator) -> np.ndarray:
    """Segments of 30..600 frames with random categories: stands in for anchors' reference labels."""
    out = np.empty(n, dtype=np.int64)
    s = 0
    while s < n:
        e = min(n, s + int(rng.integers(30, 600)))
        out[s:e] = rng.integers(0, n_categories)
        s = e
    return out


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * RSS_PAGE


class PeakRss:
    """Samples this process's RSS every 2 ms while active; ``extra`` = peak - RSS at start."""

    def __init__(self) -> None:
        self.start = self.peak = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, _rss_bytes())
            time.sleep(0.002)

    def __enter__(self) -> "PeakRss":
        self.start = self.peak = _rss_bytes()
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss_bytes())

    @property
    def extra(self) -> int:
        return self.peak - self.start


def matmul_floor(query: torch.Tensor, train: torch.Tensor, rows: int) -> Callable[[], None]:
    """The floor: chunked fp32 torch.mm of every query against every training frame, nothing else."""
    buf = torch.empty((rows, train.shape[0]), dtype=torch.float32)

    def run() -> None:
        for s in range(0, query.shape[0], rows):
            e = min(s + rows, query.shape[0])
            torch.mm(query[s:e], train.T, out=buf[: e - s])

    return run


def full_pipeline(query: np.ndarray, n_train: int, ref: np.ndarray, typical: dict, **ds_kwargs):
    """DS of every query vs the training frames, profiles from the training rows, labels."""

    def run():
        ds = ds_histograms(query, query[:n_train], **ds_kwargs)
        prof = labelling.build_profiles(ds[:n_train], typical, ref)
        labels, div = labelling.label_frames(ds, prof)
        return ds, prof, labels

    return run


def new_video_pipeline(query: np.ndarray, train: np.ndarray, n_profile: int, ref: np.ndarray, typical: dict):
    """As ``full_pipeline`` but against training frames that are not among the queries."""

    def run():
        ds = ds_histograms(query, train)
        prof = labelling.build_profiles(ds[:n_profile], typical, ref)
        return labelling.label_frames(ds, prof)

    return run


def bf16_effect_on_real_embeddings(folder: Path) -> dict:
    """fp32 vs bf16 DS, profiles and labels on a kept quality-bench data folder's latest run."""
    from annotator.core.anchors import reference_labels
    from server.runs.paths import DataDir
    from server.runs.pipeline import embeddings_path, run_codes
    from store import open_store

    data = DataDir(folder / "scenemark.db")
    if not data.db.is_file():
        raise SystemExit(f"--real {folder}: no scenemark.db there; expected a folder kept by bench/quality.py --keep")
    store = open_store(data.db)
    runs = [r for r in store.list_runs(status="done")]
    if not runs:
        raise SystemExit(f"--real {folder}: no finished training run in {data.db}")
    run = max(runs, key=lambda r: r.id)
    anchors, typical_codes = store.anchors(run.video_id), store.typical_frames(run.video_id)
    codes = run_codes(store, anchors, typical_codes)
    cfg = (run.config or {}).get("profile", {})
    z_train = np.load(embeddings_path(data, run.id, run.video_id))
    ref = reference_labels(anchors, len(z_train), codes)
    typical = {i: typical_codes.get(c) for i, c in enumerate(codes)}
    others = sorted(int(f.stem.split("-v")[1]) for f in data.run_dir(run.id).glob("embeddings-v*.npy"))
    out: dict = {"folder": str(folder), "run": run.id, "training_video": run.video_id, "videos": {}}
    prof = {}
    for dtype in MATMUL_DTYPES:
        ds = ds_histograms(z_train, z_train, matmul_dtype=dtype)
        prof[dtype] = labelling.build_profiles(
            ds, typical, ref, **{k: cfg[k] for k in ("sigma", "min_members") if k in cfg}
        )
    for vid in others:
        z = z_train if vid == run.video_id else np.load(embeddings_path(data, run.id, vid))
        res = {}
        for dtype in MATMUL_DTYPES:
            ds = ds_histograms(z, z_train, matmul_dtype=dtype)
            labels, div = labelling.label_frames(ds, prof[dtype])
            res[dtype] = (ds.astype(np.float64), labels, div)
        (d32, l32, j32), (d16, l16, j16) = res["float32"], res["bfloat16"]
        out["videos"][vid] = {
            "frames": int(len(z)),
            "mass_moved_fraction": round(float(np.abs(d16 - d32).sum(axis=1).mean() / 2), 5),
            "labels_changed_fraction": round(float((l16 != l32).mean()), 5),
            "max_js_change": round(float(np.abs(j16 - j32).max()), 5),
        }
    return out


def per_frame_loop(query: torch.Tensor, train: torch.Tensor, bins: int) -> Callable[[], None]:
    """The naive way, per query frame: its similarity row (one matvec), then np.histogram."""
    edges = np.linspace(-1.0, 1.0, bins + 1)

    def run() -> None:
        for q in query:
            np.histogram(torch.mv(train, q).numpy(), bins=edges)

    return run


def histogram_only_loop(query: torch.Tensor, train: torch.Tensor, bins: int) -> Callable[[], None]:
    """np.histogram per frame on rows computed beforehand (untimed): the loop's binning alone."""
    edges = np.linspace(-1.0, 1.0, bins + 1)
    rows = torch.mm(query, train.T).numpy()

    def run() -> None:
        for r in rows:
            np.histogram(r, bins=edges)

    return run


def interleaved_medians(fns: dict[str, Callable[[], object]], reps: int) -> dict[str, tuple[float, float]]:
    """(median wall s, median CPU s) of each function over ``reps`` rounds, the functions interleaved."""
    times: dict[str, list[tuple[float, float]]] = {k: [] for k in fns}
    for _ in range(reps):
        for k, f in fns.items():
            w0, c0 = time.perf_counter(), time.process_time()
            f()
            times[k].append((time.perf_counter() - w0, time.process_time() - c0))
    return {k: (statistics.median(w for w, _ in v), statistics.median(c for _, c in v)) for k, v in times.items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--queries", type=int, default=36924)
    ap.add_argument("--train", type=int, default=25000)
    ap.add_argument("--dim", type=int, default=128)
    ap.add_argument("--bins", type=int, default=DEFAULT_BINS)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--loop-frames", type=int, default=300, help="subset timed for the per-frame loop")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, help="torch threads (default: torch's); 1 is steadier on a loaded machine")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    ap.add_argument("--real", type=Path, help="data folder kept by bench/quality.py --keep: bf16 vs fp32 there")
    args = ap.parse_args(argv)
    if not 0 < args.train <= args.queries:
        ap.error("--train must be in 1..--queries (the training frames are the first queries)")

    if args.threads is not None:
        if args.threads < 1:
            ap.error("--threads must be at least 1")
        torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    query = unit_vectors(args.queries, args.dim, rng)
    ref = toy_reference_labels(args.train, 3, rng)
    # Two operator-picked typical frames, one chosen automatically (exercises the medoid search).
    typical = {0: int(np.flatnonzero(ref == 0)[0]) if (ref == 0).any() else None,
               1: int(np.flatnonzero(ref == 1)[-1]) if (ref == 1).any() else None, 2: None}
    q_t = torch.from_numpy(query)
    rows = FLOOR_CHUNK_ROWS
    backend = "numba" if numba_available() else "torch"

    floor = matmul_floor(q_t, q_t[: args.train], rows)
    full = full_pipeline(query, args.train, ref, typical)
    full_bf16 = full_pipeline(query, args.train, ref, typical, matmul_dtype="bfloat16")
    new_video = new_video_pipeline(query, unit_vectors(args.train, args.dim, rng), args.train, ref, typical)

    # Warm-up (numba compile / load from cache, MKL and oneDNN init), then memory on one run.
    ds_histograms(query[:64], query[:256])
    ds_histograms(query[:64], query[:256], matmul_dtype="bfloat16")
    floor()
    tracemalloc.start()
    with PeakRss() as rss:
        ds, prof, labels = full()
    _, traced_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()

    timed = interleaved_medians({"floor": floor, "full": full, "new_video": new_video}, args.reps)
    med = {k: w for k, (w, _) in timed.items()}
    cpu = {k: c for k, (_, c) in timed.items()}

    # Components of the full pipeline (one run each; they are small next to DS).
    t0 = time.perf_counter()
    ds_only = ds_histograms(query, query[: args.train])
    t_ds = time.perf_counter() - t0
    t0 = time.perf_counter()
    prof2 = labelling.build_profiles(ds_only[: args.train], typical, ref)
    t_scp = time.perf_counter() - t0
    t0 = time.perf_counter()
    labelling.label_frames(ds_only, prof2)
    t_label = time.perf_counter() - t0

    n_loop = min(args.loop_frames, args.queries)
    loops = interleaved_medians(
        {
            "naive": per_frame_loop(q_t[:n_loop], q_t[: args.train], args.bins),
            "hist": histogram_only_loop(q_t[:n_loop], q_t[: args.train], args.bins),
        },
        max(1, args.reps),
    )
    t_loop_full = loops["naive"][0] * args.queries / n_loop
    t_hist_plus_floor = loops["hist"][0] * args.queries / n_loop + med["floor"]

    t0 = time.perf_counter()
    ds_bf, _, labels_bf = full_bf16()
    t_bf16 = time.perf_counter() - t0
    moved = float(np.abs(ds_bf.astype(np.float64) - ds).sum(axis=1).mean() / 2)

    report = {
        "queries": args.queries,
        "train": args.train,
        "dim": args.dim,
        "bins": args.bins,
        "reps": args.reps,
        "backend": backend,
        "torch_threads": torch.get_num_threads(),
        "floor_chunk_rows": rows,
        "floor_matmul_s": round(med["floor"], 4),
        "full_ds_scp_labels_s": round(med["full"], 4),
        "ratio_full_to_floor": round(med["full"] / med["floor"], 3),
        "cpu_ratio_full_to_floor": round(cpu["full"] / cpu["floor"], 3),
        "new_video_ds_labels_s": round(med["new_video"], 4),
        "ratio_new_video_to_floor": round(med["new_video"] / med["floor"], 3),
        "cpu_ratio_new_video_to_floor": round(cpu["new_video"] / cpu["floor"], 3),
        "target_ratio_full_to_floor": 1.5,
        "components_s": {"ds": round(t_ds, 4), "profiles": round(t_scp, 4), "labels": round(t_label, 4)},
        "loop_frames_timed": n_loop,
        "loop_per_frame_ms": round(1000 * loops["naive"][0] / n_loop, 4),
        "loop_extrapolated_s": round(t_loop_full, 3),
        "speedup_vs_loop": round(t_loop_full / med["full"], 2),
        "target_speedup_vs_loop": 5.0,
        "histogram_only_per_frame_ms": round(1000 * loops["hist"][0] / n_loop, 4),
        "speedup_vs_floor_plus_histogram_loop": round(t_hist_plus_floor / med["full"], 2),
        "peak_extra_rss_mib": round(rss.extra / 2**20, 1),
        "peak_tracemalloc_mib": round(traced_peak / 2**20, 1),
        "target_peak_extra_mib": 1024,
        "bf16_full_s_single_run": round(t_bf16, 4),
        "bf16_mass_moved_fraction": round(moved, 5),
        "bf16_label_agreement": round(float((labels_bf == labels).mean()), 5),
        "auto_chosen_notes": [n for n, a in zip(prof.notes, prof.auto_chosen) if a],
        "load_average": [round(x, 2) for x in os.getloadavg()],
    }
    if args.real is not None:
        report["bf16_on_real_embeddings"] = bf16_effect_on_real_embeddings(args.real)
    report["meets_targets"] = bool(
        report["ratio_full_to_floor"] <= 1.5
        and report["speedup_vs_loop"] >= 5.0
        and report["peak_extra_rss_mib"] < 1024
    )
    report["cpu"] = cpu_description()  # figures from different boxes are never compared blind
    if not args.json:
        print(machine_line(report["cpu"]))
    if args.json:
        print(json.dumps(report))
    else:
        print(f"DS bench: {args.queries} queries x {args.train} training frames, D={args.dim}, "
              f"{args.bins} bins, backend {backend}, {torch.get_num_threads()} torch threads, "
              f"median of {args.reps}")
        rows_out = [
            ("floor: chunked fp32 matmul", f"{med['floor']:.3f} s", ""),
            ("full: DS + SCP + labels", f"{med['full']:.3f} s",
             f"{report['ratio_full_to_floor']:.2f}x floor (target <= 1.5); CPU time "
             f"{report['cpu_ratio_full_to_floor']:.2f}x"),
            ("  DS / profiles / labels", f"{t_ds:.3f} / {t_scp:.3f} / {t_label:.3f} s",
             "the queries include the training frames: their block is symmetric, half computed"),
            ("same for a new video", f"{med['new_video']:.3f} s",
             f"{report['ratio_new_video_to_floor']:.2f}x floor; CPU time {report['cpu_ratio_new_video_to_floor']:.2f}x "
             "(no frame shared: every similarity computed)"),
            ("per-frame loop (matvec+histogram)", f"{t_loop_full:.2f} s",
             f"extrapolated from {n_loop} frames; full is {report['speedup_vs_loop']:.1f}x faster (target >= 5)"),
            ("floor + per-frame np.histogram", f"{t_hist_plus_floor:.2f} s",
             f"the loop's binning alone plus the floor; full is {report['speedup_vs_floor_plus_histogram_loop']:.1f}x faster"),
            ("peak extra memory", f"{report['peak_extra_rss_mib']:.0f} MiB RSS",
             f"{report['peak_tracemalloc_mib']:.0f} MiB traced (target < 1024)"),
            ("bf16 matmul variant", f"{t_bf16:.3f} s",
             f"moves {100 * moved:.3f} % of histogram mass; labels agree {100 * report['bf16_label_agreement']:.2f} %"),
        ]
        for name, val, note in rows_out:
            print(f"  {name:30s} {val:>24s}  {note}")
        real = report.get("bf16_on_real_embeddings")
        if real:
            print(f"  bf16 vs fp32 on real embeddings ({real['folder']}, run {real['run']}, "
                  f"training video {real['training_video']}):")
            for vid, r in real["videos"].items():
                print(f"    video {vid} ({r['frames']} frames): mass moved {100 * r['mass_moved_fraction']:.2f} %, "
                      f"labels changed {100 * r['labels_changed_fraction']:.2f} %, max JS-D change {r['max_js_change']:.4f}")
        print("  load average:", " ".join(f"{x:.2f}" for x in report["load_average"]))
        print("  meets targets:", report["meets_targets"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
