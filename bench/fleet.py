"""Fleet labelling: drives per hour in process against Ray with 1 and 2 local workers.

A transfer run is trained on the first committed MetaDrive drive (bench/drives/metadrive); the
next ``--drives`` drives are then labelled with it three ways, each into a fresh data folder so
every drive is decoded again (as a new fleet's footage is): in this process
(``server.runs.fleet.label_drives``, what ``scenemark label`` runs), and as Ray tasks on a local
cluster of 1 and of 2 CPUs (``--ray``: one task per drive, the run's model through the object
store). Also the overhead Ray adds per drive: a task that only fetches the model from the object
store and returns (median of 20), and the size of that model. Labels of every path must agree.

    python bench/fleet.py [--drives 4] [--json] [--address ray://host:10001]

``--address`` also labels the drives on an existing cluster (its workers must reach the drive
paths; GPU workers embed with CUDA). Prints the CPU and its flags beside the figures.
"""

from __future__ import annotations

import argparse
import json
import pickle
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from annotator.core.anchors import Anchor
from annotator.core.machine import cpu_description, machine_line
from server.runs import fleet, pipeline
from server.runs.ingest import ingest
from server.runs.paths import DataDir
from store import open_store
from generalise import read_drive_anchors  # noqa: E402  (the recorder's anchor files, as the yardstick reads them)

DRIVES = ROOT / "bench" / "drives" / "metadrive"
NAMES = ("md_s105", "md_s101", "md_s102", "md_s104", "md_s106", "md_s107")


def anchors_of(name: str) -> list[Anchor]:
    return read_drive_anchors(DRIVES / f"{name}_anchors.json")


def label_into_fresh_folder(work: Path, tag: str, source: DataDir, run_id: int, paths: list[Path], address) -> tuple[float, dict]:
    """Seconds to label ``paths`` into a copy of the source store's run (a fresh data folder, so
    nothing is cached), and each drive's labels."""
    import shutil

    folder = work / tag
    shutil.copytree(source.db.parent, folder, ignore=shutil.ignore_patterns("cache"))
    data = DataDir(folder / source.db.name)
    with open_store(data.db) as store:
        t = time.perf_counter()
        outcomes = fleet.label_drives(store, data, run_id, paths, ray_address=address)
        seconds = time.perf_counter() - t
        bad = [o for o in outcomes if o.error]
        if bad:
            raise SystemExit(f"{tag}: {bad[0].path}: {bad[0].error}")
        labels = {Path(o.path).name: store.predictions(run_id, o.video_id).label_index.tolist() for o in outcomes}
    return seconds, labels


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drives", type=int, default=4, help=f"drives to label (1 to {len(NAMES) - 1})")
    ap.add_argument("--address", help="also label on the Ray cluster at this address")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    ray = fleet.ray_module()
    log = (lambda s: print(s, file=sys.stderr, flush=True)) if args.json else print
    cpu = cpu_description()
    log(machine_line(cpu))
    paths = [DRIVES / f"{n}.mp4" for n in NAMES[1:1 + args.drives]]
    frames = 0
    with tempfile.TemporaryDirectory(prefix="scenemark-fleet-") as tmp:
        work = Path(tmp)
        source = DataDir(work / "source" / "scenemark.db")
        with open_store(source.db) as store:
            video = ingest(store, source, DRIVES / f"{NAMES[0]}.mp4").video
            store.replace_anchors(video.id, anchors_of(NAMES[0]), None, "bench")
            config = pipeline.train_config_for("transfer", video.fps)
            run = pipeline.create_training_run(store, video, "transfer", config, pipeline.profile_config_for("transfer"))
            pipeline.execute_run(store, source, run.id)
            model = pipeline.run_model(store, source, run.id)
        report = {"cpu": cpu, "drives": [p.name for p in paths], "runs": {}}
        results = {}
        ways = [("in_process", False, None), ("ray_1_worker", None, 1), ("ray_2_workers", None, 2)]
        if args.address:
            ways.append(("ray_cluster", args.address, None))
        for tag, address, cpus in ways:
            if cpus is not None:
                ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False)
            elif address:
                ray.init(address=address, log_to_driver=False)
            try:
                seconds, labels = label_into_fresh_folder(work, tag, source, run.id, paths, address)
                overhead = None
                if ray.is_initialized():
                    ref = ray.put(model)
                    noop = ray.remote(num_cpus=1)(lambda m: len(m.stored.codes))
                    ray.get(noop.remote(ref))  # a worker started and the model fetched once
                    times = []
                    for _ in range(20):
                        t = time.perf_counter()
                        ray.get(noop.remote(ref))
                        times.append(time.perf_counter() - t)
                    overhead = statistics.median(times)
            finally:
                if ray.is_initialized():
                    ray.shutdown()
            frames = sum(len(v) for v in labels.values())
            results[tag] = labels
            report["runs"][tag] = {"seconds": round(seconds, 1), "drives_per_hour": round(3600 * len(paths) / seconds, 1),
                                   "frames_per_second": round(frames / seconds, 1),
                                   "task_overhead_ms": None if overhead is None else round(1000 * overhead, 1)}
            r = report["runs"][tag]
            log(f"{tag:<14} {seconds:7.1f} s for {len(paths)} drives ({frames} frames): {r['drives_per_hour']:6.1f} drives/h, "
                f"{r['frames_per_second']:6.1f} frames/s" + ("" if overhead is None else f"; a no-op task with the model "
                                                             f"{1000 * overhead:.1f} ms"))
        report["model_bytes"] = len(pickle.dumps(model))
        base = results["in_process"]
        report["labels_agree_with_in_process"] = {
            tag: round(float(np.mean([np.mean(np.asarray(r[n]) == np.asarray(base[n])) for n in base])), 4) for tag, r in results.items()}
        log(f"model in the object store: {report['model_bytes'] / 1e6:.2f} MB; labels agreeing with in-process: "
            + ", ".join(f"{t} {100 * a:.1f} %" for t, a in report["labels_agree_with_in_process"].items()))
    if args.json:
        print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
