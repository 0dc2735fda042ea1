"""Issue 5's loop on the demo: press Train in the page, wait for the predictions on screen;
meanwhile measure slider -> frame on the page while the worker trains.

    python bench/retrain.py [--minutes 3] [--preset auto|fast|paper|transfer] [--steps N] [--precision auto|bf16|fp32]
                            [--anchoring-seconds T] [--no-prefetch] [--json] [--keep DIR]

Drives the page's own handles in-process (the same callbacks a browser fires). Prints seconds from
the press to the prediction strip being shown, split into the job's stages, and the slider ->
frame latency p50/p95 while training, for two presses: the first on a freshly ingested video
(a transfer run computes the video's features then), and a second after one more anchor, as
in a driver's next round (the features come from the cache). Targets, each press: <= 300 s on
this 2-core CPU; p95 <= 100 ms.
``--preset auto`` (the default) presses Train with the page's own default, the machine's choice
(server.runs.pipeline.choose_preset: fast with AMX or a GPU, transfer elsewhere). Where that is
transfer, the page computes the video's features in the background from the moment it opens
(server.runs.prefetch); ``--anchoring-seconds T`` gives it T seconds of a driver scrubbing
before the first press, ``--no-prefetch`` turns it off.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

from annotator.method.train import resolve_device, resolve_precision
from server.runs import pipeline
from server.runs.demo import prepare_demo
from server.runs.paths import DataDir
from server.web.app import AnnotatorApp
from store import open_store
from annotator.core.machine import cpu_description, machine_line

TARGET_S, TARGET_SCRUB_P95_MS = 300.0, 100.0


def press_train(app: AnnotatorApp, page, video, rng: random.Random) -> dict:
    """Press the page's Train and scrub every 0.2 s until the new run's predictions are on screen:
    seconds from the press, when each stage of the job began, and slider -> frame latencies."""
    before = {r.id for r in app.store.list_runs(video.id)}
    review = page.panels["review"]
    t0 = time.perf_counter()
    page.buttons["Train"].value = True
    latencies, stages = [], {}
    while True:
        run = page.review_run
        if run is not None and run.id not in before and review.data is not None:
            break
        failed = [r for r in app.store.list_runs(video.id) if r.id not in before and r.status == "failed"]
        if failed:
            raise SystemExit(f"run {failed[0].id} failed: {failed[0].error}")
        job = app.jobs.active_job(video.id)
        if job is not None and job.stage:
            stages.setdefault(job.stage, round(time.perf_counter() - t0, 1))
        latencies.append(scrub_once(page, video, rng))  # while the worker trains
        time.sleep(0.2)
        if time.perf_counter() - t0 > 3600:
            raise SystemExit("no predictions after an hour")
    return {"seconds_to_predictions_on_screen": round(time.perf_counter() - t0, 1), "stage_started_at_s": stages,
            "scrub_while_training_ms": latency_summary(latencies)}


def scrub_once(page, video, rng: random.Random) -> float:
    """Milliseconds from a slider message to its frame shown, in this process."""
    t = time.perf_counter()
    page.player.slider.value = rng.randrange(video.frame_count)
    page.wait_shown()
    return (time.perf_counter() - t) * 1e3


def latency_summary(latencies: list[float]) -> dict:
    lat = np.array(latencies)
    return {"n": len(lat), "p50": round(float(np.percentile(lat, 50)), 1), "p95": round(float(np.percentile(lat, 95)), 1)}


def anchor_for(page, video, seconds: float, rng: random.Random) -> dict:
    """A driver's time with the page before the first press: scrubbing every 0.2 s for ``seconds``
    (the page computes the video's features in the background meanwhile)."""
    latencies, t0 = [], time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        latencies.append(scrub_once(page, video, rng))
        time.sleep(0.2)
    return {"seconds": seconds, "scrub_ms": latency_summary(latencies) if latencies else None}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=3.0)
    ap.add_argument("--preset", default=pipeline.AUTO_PRESET, choices=(pipeline.AUTO_PRESET, *pipeline.PRESETS))
    ap.add_argument("--steps", type=int, help="override the preset's training steps")
    ap.add_argument("--precision", choices=("auto", "bf16", "fp32"),
                    help="force one (fp32 on an AMX box stands in for a CPU without fast bf16)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="another field of the preset's config, as `scenemark train --set` (e.g. ahead_weight=1)")
    ap.add_argument("--anchoring-seconds", type=float, default=0.0, metavar="T",
                    help="scrub for T seconds with the page open before the first press, as a driver anchoring "
                         "(the page computes the transfer features meanwhile); default 0: press at once")
    ap.add_argument("--no-prefetch", action="store_true",
                    help="the page does not compute the features ahead: the first press computes them")
    ap.add_argument("--keep", help="data folder to use and keep (default: a temporary one)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    report_to = sys.stdout
    if args.json:
        sys.stdout = sys.stderr  # viser's banner and the demo's progress must not come before the JSON
    tmp = None if args.keep else tempfile.TemporaryDirectory(prefix="scenemark-retrain-")
    data = DataDir(Path(args.keep or tmp.name) / "scenemark.db")
    store = open_store(data.db)
    part1, _ = prepare_demo(store, data, minutes=args.minutes)
    overrides = {k: v for k, v in (("steps", args.steps), ("precision", args.precision)) if v}
    try:
        overrides.update(pipeline.parse_settings(pipeline.resolve_preset(args.preset).preset, args.set))
    except pipeline.PipelineError as exc:
        raise SystemExit(f"--set: {exc}") from None
    overrides = overrides or None
    app = AnnotatorApp.start(store, data, part1.video, part1.cache, port=0, per_client=False, train_overrides=overrides,
                             prefetch_features=False if args.no_prefetch else None)
    asked = args.precision or "auto"
    out: dict = {"frames": part1.video.frame_count, "preset": args.preset, "settings": args.set, "precision": asked,
                 "precision_used": resolve_precision(resolve_device(None), asked),
                 "load_before": os.getloadavg()[0]}
    try:
        page = app.open_session(app.server.gui, None)
        page.wait_shown()
        review = page.panels["review"]
        if args.preset != pipeline.AUTO_PRESET:
            review.handles.preset.value = args.preset
        out["preset"] = review.handles.preset.value
        out["prefetch"] = app.prefetch is not None
        out["anchoring"] = anchor_for(page, part1.video, args.anchoring_seconds, random.Random(2))
        out["features_cached_at_press"] = pipeline.features_cached(data, part1.video, ahead=True)
        first = press_train(app, page, part1.video, random.Random(0))
        out.update(first)  # the first press computes the video's features; they are cached for every later one
        # A driver's next round: one more anchor (the middle of the longest segment, its own label, so
        # the reference does not change), then Train again; the features are read from the cache now.
        anchors = store.anchors(part1.video.id)
        ends = [*(a.frame for a in anchors[1:]), part1.video.frame_count]
        longest = max(range(len(anchors)), key=lambda i: ends[i] - anchors[i].frame)
        page.player.slider.value = (anchors[longest].frame + ends[longest]) // 2
        page.wait_shown()
        page.panels["anchors"].drop_anchor(anchors[longest].label)
        while app.jobs.active_job(part1.video.id) is not None:  # the first job may still be closing
            time.sleep(0.1)
        out["second_press"] = press_train(app, page, part1.video, random.Random(1))
        out["run"] = page.review_run.id
        out["load_after"] = os.getloadavg()[0]
    finally:
        app.close()
        store.close()
    presses = (out, out["second_press"])
    out["targets_met"] = {"train_to_screen": all(p["seconds_to_predictions_on_screen"] <= TARGET_S for p in presses),
                          "scrub_p95": all(p["scrub_while_training_ms"]["p95"] <= TARGET_SCRUB_P95_MS for p in presses)}
    out["cpu"] = cpu_description()  # figures from different boxes are never compared blind
    if not args.json:
        print(machine_line(out["cpu"]))
    if args.json:
        print(json.dumps(out, indent=2), file=report_to)
    else:
        print(f"demo part I, {out['frames']} frames, {out['preset']} preset (asked: {args.preset}), precision {out['precision']} -> {out['precision_used']} (load {out['load_before']:.1f} -> {out['load_after']:.1f})")
        a = out["anchoring"]
        print(f"  features computed by the page ahead of the first press: {'yes' if out['prefetch'] else 'no'}; "
              f"{a['seconds']:g} s with the page before it"
              + (f" (slider -> frame p50 {a['scrub_ms']['p50']} ms, p95 {a['scrub_ms']['p95']} ms)" if a["scrub_ms"] else "")
              + f"; features cached at the press: {'yes' if out['features_cached_at_press'] else 'no'}")
        for name, press in (("first press", out), ("second press, one more anchor", out["second_press"])):
            print(f"  {name}: Train pressed -> predictions on screen {press['seconds_to_predictions_on_screen']} s "
                  f"(target <= {TARGET_S:.0f} s); stages began at {press['stage_started_at_s']}")
            s = press["scrub_while_training_ms"]
            print(f"    slider -> frame while training: p50 {s['p50']} ms, p95 {s['p95']} ms over {s['n']} seeks "
                  f"(target p95 <= {TARGET_SCRUB_P95_MS:.0f} ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
