"""Benchmark the annotator's frame path: slider message -> new frame sent, and real-time playback.

On the 60 s, 30 fps, 720p long-GOP drive of bench/frames.py (generated once into bench/out/,
cached into bench/out/scrub-data/), one annotator app runs in this process with one connected
websocket client (a minimal stand-in for a browser: it speaks viser's protocol and drains what
it is sent, so every frame really goes out over a socket). Then:

- scrub: the client moves the slider to random frames, one message every ``--interval-ms``
  (a dragging browser sends at most one per ~50 ms). Latency, server side, from the moment viser
  received the slider message (the handle's update timestamp) to the moment the new frame was
  handed to viser and flushed. Target p95 <= 50 ms. Every frame sent is checked against the
  barcode it shows.
- burst: ten slider messages back to back; the frames shown must be a subsequence of the
  requests in order, ending with the last ("latest request wins": never an older frame after a
  newer one).
- playback at 1x for ``--play-seconds``: frames shown per wall second (target: the video's 30)
  and frames skipped.

``--with-training`` first starts a background training job (fast preset) on the bench video (six
anchors cycling SR/TR/AT) and scrubs only once it trains: slider -> frame while a worker process
competes for the CPU (target p95 <= 100 ms); the job is cancelled afterwards.

``--mode inprocess`` sets the slider from a thread in this process instead of sending a
websocket message (the server path without the websocket receive). The machine is shared:
figures are noisy; the report says which mode produced them.

    python bench/scrub.py            # table
    python bench/scrub.py --json     # one JSON object
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import random
import shutil
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]

import msgspec
import viser
from viser import _messages
from websockets.sync.client import connect

from annotator.core.anchors import Anchor
from server.runs.ingest import IngestResult, ingest
from server.runs.paths import DataDir
from server.web.app import AnnotatorApp
from server.web.gui import handle_id, jpeg_of, last_update_time
from server.web.session import ClientSession
from store import Store, open_store
from annotator.core.machine import cpu_description, machine_line

_spec = importlib.util.spec_from_file_location("bench_frames", ROOT / "bench" / "frames.py")
bench_frames = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench_frames)

P95_TARGET_MS = 50.0
P95_TARGET_WITH_TRAINING_MS = 100.0
TRAINING_START_TIMEOUT_S = 300.0  # the worker imports torch and loads frames first; slow on a loaded machine


def start_training(app: AnnotatorApp) -> dict:
    """Anchor the bench video and start a fast-preset job; returns once it has trained a step."""
    video, n = app.video, app.cache.n_frames
    codes = ("SR", "TR", "AT")
    anchors = [Anchor(k, codes[i % 3]) for i, k in enumerate(range(0, n, max(1, n // 6)))]
    app.store.replace_anchors(video.id, anchors, None, "bench")
    run = app.jobs.start(video.id, "fast")
    started = time.monotonic()
    while True:
        progress = app.jobs.progress(run.id)
        if progress.step >= 1 or not progress.active:
            break
        if time.monotonic() - started > TRAINING_START_TIMEOUT_S:
            raise TimeoutError(f"run {run.id} trained no step in {TRAINING_START_TIMEOUT_S:g} s")
        time.sleep(0.2)
    if not progress.active:
        raise RuntimeError(f"training run {run.id} ended before the scrub: {progress.status} {progress.error}")
    return {"run": run.id, "seconds_to_first_step": round(time.monotonic() - started, 1), "step_at_start": progress.step,
            "total_steps": progress.total}


def stop_training(app: AnnotatorApp, training: dict) -> dict:
    """Record how far the job got while the bench ran, then cancel it and wait for it to stop."""
    progress = app.jobs.progress(training["run"])
    training = {**training, "step_at_end": progress.step, "status_at_end": progress.status}
    if progress.active:
        app.jobs.cancel(training["run"])
        training["final_status"] = app.jobs.wait(training["run"], 120).status
    return training


class Browser:
    """A websocket client speaking viser's protocol: sends the first camera message, drains the rest."""

    def __init__(self, port: int):
        self.socket = connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None)
        self.received_bytes = 0
        threading.Thread(target=self._drain, daemon=True).start()
        camera = _messages.ViewerCameraMessage((1.0, 0, 0, 0), (0, 0, 1.0), 1.0, 0.01, 100.0, 720, 1280, (0, 0, 0), (0, 0, 1.0))
        self.send(camera)

    def _drain(self) -> None:
        try:
            while True:
                self.received_bytes += len(self.socket.recv())
        except Exception:  # closed at the end of the run
            return

    def send(self, message: _messages.Message) -> None:
        """Send one viser message."""
        self.socket.send(msgspec.msgpack.encode(message.as_serializable_dict()))

    def close(self) -> None:
        """Close the connection."""
        self.socket.close()


CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


class Chromium:
    """Headless Chromium (Playwright) on the app's page: clicks the Frame slider's track at a fraction."""

    def __init__(self, url: str, executable: str):
        from playwright.sync_api import sync_playwright  # only this mode needs it

        self._playwright = sync_playwright().start()
        self._browser = self._playwright.chromium.launch(executable_path=executable, args=CHROMIUM_ARGS)
        self.page = self._browser.new_page(viewport={"width": 1500, "height": 950})
        self.page.goto(url)
        self.page.get_by_text("scenemark ready").first.wait_for(timeout=30000)
        thumb = self.page.get_by_role("slider").first
        thumb.focus()
        self.page.keyboard.press("End")  # the thumb's two extreme positions give the track's ends
        time.sleep(0.3)
        right = thumb.bounding_box()
        self.page.keyboard.press("Home")
        time.sleep(0.3)
        left = thumb.bounding_box()
        self._x0, self._x1 = left["x"] + left["width"] / 2, right["x"] + right["width"] / 2
        self._y = left["y"] + left["height"] / 2

        # Page-side clock of every image change (a new frame arrives as a new blob: URL).
        self.page.evaluate("""() => {
            window.__scenemarkImages = [];
            new MutationObserver(() => window.__scenemarkImages.push(performance.now()))
                .observe(document.body, {subtree: true, attributes: true, attributeFilter: ["src"]});
        }""")

    def click_slider(self, fraction: float) -> tuple[float, int]:
        """Click the slider track at ``fraction`` (0 = first frame, 1 = last); returns the page clock
        at the click and how many image changes the page had seen before it."""
        before = self.page.evaluate("() => [performance.now(), window.__scenemarkImages.length]")
        self.page.mouse.click(self._x0 + fraction * (self._x1 - self._x0), self._y)
        return before[0], before[1]

    def image_change_after(self, seen: int, timeout: float = 2.0) -> float | None:
        """The page clock of the first image change after ``seen`` changes (None: none in time)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            times = self.page.evaluate(f"() => window.__scenemarkImages.slice({seen})")
            if times:
                return times[0]
            time.sleep(0.002)
        return None

    def close(self) -> None:
        """Close the browser."""
        self._browser.close()
        self._playwright.stop()


class ShownLog:
    """Wraps a session's render-loop ``show``: records (frame, wall time after the flush)."""

    def __init__(self, session: ClientSession):
        self.entries: list[tuple[int, float]] = []
        self._show = session.loop.show
        self._cond = threading.Condition()
        session.loop.show = self

    def __call__(self, frame: int) -> None:
        self._show(frame)
        with self._cond:
            self.entries.append((frame, time.time()))
            self._cond.notify_all()

    def wait_for(self, frame: int, after: int, timeout: float = 5.0) -> tuple[int, float] | None:
        """The first entry at index >= ``after`` showing ``frame``."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for entry in self.entries[after:]:
                    if entry[0] == frame:
                        return entry
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)


def percentiles(ms: list[float]) -> dict[str, float]:
    """p50, p95 and max of a list of milliseconds."""
    values = np.asarray(ms)
    return {"p50": float(np.percentile(values, 50)), "p95": float(np.percentile(values, 95)), "max": float(values.max())}


def sent_barcode(session: ClientSession) -> int:
    """The frame index shown in the JPEG bytes last handed to viser."""
    jpeg = np.frombuffer(jpeg_of(session.player.image), np.uint8)
    return bench_frames.read_index(cv2.cvtColor(cv2.imdecode(jpeg, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB))


def prepare(seconds: int) -> tuple[DataDir, Store, IngestResult, float]:
    """The benchmark video, ingested into a fresh store beside a reusable frame cache."""
    video_path, _ = bench_frames.bench_video(seconds, 30, 250)
    data = DataDir(bench_frames.OUT_DIR / "scrub-data" / "scrub.db")
    data.root.mkdir(parents=True, exist_ok=True)
    for leftover in data.root.glob("scrub.db*"):
        leftover.unlink()
    shutil.rmtree(data.runs, ignore_errors=True)  # run ids restart with the fresh database
    store = open_store(data.db)
    started = time.perf_counter()
    result = ingest(store, data, video_path)
    return data, store, result, time.perf_counter() - started


def scrub_by_clicks(chromium: Chromium, session: ClientSession, log: ShownLog, requests: int, interval_ms: float,
                    rng: random.Random, page_latencies: list[float]) -> tuple[list[float], int, int]:
    """Random clicks on the slider track in Chromium: server latencies (ms), wrong frames, clicks
    without a new frame; appends click -> image changed in the page (ms) to ``page_latencies``."""
    slider = session.player.slider
    latencies, wrong, lost = [], 0, 0
    for _ in range(requests):
        tick = time.monotonic()
        before = last_update_time(slider)
        after = len(log.entries)
        clicked_at, seen = chromium.click_slider(rng.random())
        deadline = time.monotonic() + 2.0
        while last_update_time(slider) == before and time.monotonic() < deadline:
            time.sleep(0.001)
        entry = log.wait_for(int(slider.value), after, timeout=2.0)
        if entry is None:  # the click landed on the frame already shown: no message
            lost += 1
            continue
        latencies.append((entry[1] - last_update_time(slider)) * 1000)
        wrong += sent_barcode(session) != entry[0]
        changed_at = chromium.image_change_after(seen)
        if changed_at is not None:
            page_latencies.append(changed_at - clicked_at)
        time.sleep(max(0.0, interval_ms / 1000 - (time.monotonic() - tick)))
    return latencies, wrong, lost


def run(mode: str, seconds: int, requests: int, interval_ms: float, play_seconds: float, seed: int,
        chromium_path: str = "/usr/bin/chromium", with_training: bool = False) -> dict:
    """Scrub, burst and playback on one app with one connected client; the figures as a dict."""
    data, store, result, ingest_s = prepare(seconds)
    app = AnnotatorApp.start(store, data, result.video, result.cache, port=0)
    chromium = Chromium(app.url, chromium_path) if mode == "browser" else None
    browser = Browser(app.server.get_port()) if chromium is None else None
    training: dict | None = None
    try:
        deadline = time.monotonic() + 10
        while not app.sessions and time.monotonic() < deadline:
            time.sleep(0.01)
        session = next(iter(app.sessions.values()))
        session.wait_shown()
        log = ShownLog(session)
        slider = session.player.slider

        def move_slider(frame: int) -> float:
            """Deliver one slider value; returns the 'message received' time (time.time())."""
            if mode == "websocket":
                browser.send(_messages.GuiUpdateMessage(handle_id(slider), {"value": frame}))
                return -1.0  # read from the handle once viser has processed it
            received = time.time()
            threading.Thread(target=lambda: setattr(slider, "value", frame)).start()
            return received

        rng = random.Random(seed)
        n = result.cache.n_frames
        page_latencies: list[float] = []

        def scrub() -> tuple[list[float], int, int]:
            """``requests`` random slider moves: latencies (ms), wrong frames, moves without a new frame."""
            if chromium is not None:
                return scrub_by_clicks(chromium, session, log, requests, interval_ms, rng, page_latencies)
            latencies, wrong, lost, previous = [], 0, 0, session.frame
            for _ in range(requests):
                frame = rng.randrange(n)
                while frame == previous:
                    frame = rng.randrange(n)
                tick = time.monotonic()
                after = len(log.entries)
                received = move_slider(frame)
                entry = log.wait_for(frame, after)
                if entry is None:
                    lost += 1
                    continue
                if mode == "websocket":
                    received = last_update_time(slider)
                latencies.append((entry[1] - received) * 1000)
                wrong += sent_barcode(session) != frame
                previous = frame
                time.sleep(max(0.0, interval_ms / 1000 - (time.monotonic() - tick)))
            return latencies, wrong, lost

        baseline = baseline_page = None
        if with_training:
            # The same scrub first without a job: the with-training figure is read against it (same process).
            quiet, _, _ = scrub()
            baseline = percentiles(quiet)
            baseline_page = percentiles(page_latencies) if page_latencies else None
            page_latencies.clear()
            training = start_training(app)
        latencies, wrong, lost = scrub()

        # Burst: ten messages back to back (not in browser mode: clicks cannot be sent that fast).
        session.wait_shown()
        burst = [rng.randrange(n) for _ in range(10)] if chromium is None else []
        after = len(log.entries)
        for frame in burst:
            move_slider(frame)
        if burst:
            log.wait_for(burst[-1], after)
        session.wait_shown()
        shown = [f for f, _ in log.entries[after:]]
        position, in_order = 0, True
        for f in shown:
            try:
                position = burst.index(f, position) + 1
            except ValueError:
                in_order = False
        in_order = in_order and bool(shown) and shown[-1] == burst[-1] if burst else None

        # Playback at 1x from frame 0.
        session.seek(0)
        session.wait_shown()
        after = len(log.entries)
        stats_before = (session.loop.stats.shown, session.loop.stats.skipped)
        started = time.monotonic()
        session.toggle_play()
        time.sleep(play_seconds)
        session.toggle_play()
        wall = time.monotonic() - started
        played = log.entries[after:]
        shown_count = session.loop.stats.shown - stats_before[0]
        skipped = session.loop.stats.skipped - stats_before[1]
        last = played[-1][0] if played else 0
        return {
            "mode": mode,
            "video": {"frames": n, "fps": result.cache.fps, "source": f"{result.video.width}x{result.video.height}",
                      "display": list(result.cache.display_size)},
            "ingest_s": round(ingest_s, 2),
            "scrub": {
                "requests": requests, "interval_ms": interval_ms, "latency_ms": percentiles(latencies),
                "p95_target_ms": P95_TARGET_MS, "wrong_frames": int(wrong), "lost": lost,
                "click_to_image_in_page_ms": percentiles(page_latencies) if page_latencies else None,
            },
            "burst": {"requested": burst, "shown": shown, "in_order_latest_last": in_order},
            "playback": {
                "seconds": round(wall, 3), "frames_shown": shown_count, "frames_skipped": skipped,
                "shown_per_s": round(shown_count / wall, 2), "last_frame": last,
                "expected_last_frame": int(wall * result.cache.fps),
            },
            "bytes_received_by_client": None if browser is None else browser.received_bytes,
            "training": None if training is None else {**stop_training(app, training), "latency_ms_without_job": baseline,
                                                       "click_to_image_in_page_ms_without_job": baseline_page,
                                                       "p95_target_ms": P95_TARGET_WITH_TRAINING_MS},
        }
    finally:
        if training is not None and app.jobs is not None and app.jobs.progress(training["run"]).active:
            app.jobs.cancel(training["run"])  # an error mid-bench must not leave a worker training
        if browser is not None:
            browser.close()
        if chromium is not None:
            chromium.close()
        app.close()
        store.close()


def print_table(r: dict) -> None:
    """The figures of ``run`` as a few readable lines."""
    s, p, b = r["scrub"], r["playback"], r["burst"]
    lat = s["latency_ms"]
    print(f"scrub.py ({r['mode']} mode): {r['video']['frames']} frames {r['video']['source']} at {r['video']['fps']:g} fps, "
          f"display {r['video']['display'][0]}x{r['video']['display'][1]}")
    print(f"  slider -> frame flushed: p50 {lat['p50']:.1f} ms  p95 {lat['p95']:.1f} ms  max {lat['max']:.1f} ms  "
          f"(target p95 <= {s['p95_target_ms']:.0f}: {'met' if lat['p95'] <= s['p95_target_ms'] else 'MISSED'}); "
          f"{s['requests']} requests, {s['wrong_frames']} wrong frames, {s['lost']} lost")
    if r.get("training"):
        t = r["training"]
        met = "met" if lat["p95"] <= t["p95_target_ms"] else "MISSED"
        quiet = t["latency_ms_without_job"]
        print(f"  the slider figures above ran while training run {t['run']} (fast, {t['total_steps']} steps) trained steps "
              f"{t['step_at_start']} -> {t['step_at_end']}; target p95 <= {t['p95_target_ms']:.0f} ms: {met}")
        print(f"  the same scrub before the job: p50 {quiet['p50']:.1f} ms  p95 {quiet['p95']:.1f} ms  "
              f"(p95 ratio with/without: {lat['p95'] / quiet['p95']:.2f})")
        if t["click_to_image_in_page_ms_without_job"]:
            page = t["click_to_image_in_page_ms_without_job"]
            print(f"  before the job, in the page, click -> new image: p50 {page['p50']:.1f} ms  p95 {page['p95']:.1f} ms")
    if s["click_to_image_in_page_ms"]:
        page = s["click_to_image_in_page_ms"]
        print(f"  in the page, click -> new image: p50 {page['p50']:.1f} ms  p95 {page['p95']:.1f} ms  max {page['max']:.1f} ms")
    if b["requested"]:
        print(f"  burst of {len(b['requested'])}: shown {b['shown']} -> in order, latest last: {b['in_order_latest_last']}")
    print(f"  playback 1x: {p['frames_shown']} frames in {p['seconds']:.2f} s = {p['shown_per_s']:.1f} shown/s, "
          f"{p['frames_skipped']} skipped; last frame {p['last_frame']} (clock says {p['expected_last_frame']})")


def main(argv: list[str] | None = None) -> int:
    """Command-line entry: run the scrub, burst and playback checks; print a table or JSON."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    parser.add_argument("--mode", choices=["websocket", "inprocess", "browser"], default="websocket",
                        help="how slider values arrive: websocket (default; viser's protocol from a minimal client), "
                             "inprocess (set from a thread), browser (clicks on the slider in headless Chromium)")
    parser.add_argument("--chromium", default="/usr/bin/chromium", help="Chromium binary for --mode browser")
    parser.add_argument("--seconds", type=int, default=60, help="length of the generated video (default 60)")
    parser.add_argument("--requests", type=int, default=200, help="random slider moves (default 200)")
    parser.add_argument("--interval-ms", type=float, default=50.0, help="time between slider moves (default 50)")
    parser.add_argument("--play-seconds", type=float, default=10.0, help="playback duration (default 10)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--with-training", action="store_true",
                        help="scrub while a fast-preset training job runs on the bench video (cancelled afterwards)")
    args = parser.parse_args(argv)
    if args.requests < 1 or args.play_seconds <= 0 or args.seconds < 1:
        parser.error("--requests, --play-seconds and --seconds must be positive")
    result = run(args.mode, args.seconds, args.requests, args.interval_ms, args.play_seconds, args.seed, args.chromium,
                 with_training=args.with_training)
    result["cpu"] = cpu_description()  # figures from different boxes are never compared blind
    if not args.json:
        print(machine_line(result["cpu"]))
    if args.json:
        print(json.dumps(result))
    else:
        print_table(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
