"""The ``scenemark`` command line: the same operations the web app offers, on the same store.

Errors a user can cause (bad file, unknown video, out-of-range frame …) exit with status 1 and one
line ``scenemark: error: …``; anything else is a bug and shows its traceback.

One file of ~600 lines on purpose: the parser and one short ``cmd_*`` per subcommand, each a thin
wrapper over ``server.runs``, read together with the README's CLI table.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Iterator, Sequence

from tqdm import tqdm

from annotator.core.anchors import Anchor
from annotator.core.errors import UserError
from annotator.formats.common import DETECTABLE_FORMATS
from annotator.formats.scenemark import AnchorSet, VideoInfo, anchor_set_to_json, anchors_to_csv
from annotator.method.suggestions import NEAR_SECONDS, SUGGEST_MIN_SECONDS
from store import Store, StoreError, Video, open_store

from .runs.ingest import import_anchors, ingest, read_anchor_file
from .runs.paths import DEFAULT_DB, DataDir

if TYPE_CHECKING:
    import viser

    from .share import ShareServer
    from .web.identity import Identities


class CliError(UserError):
    """A user error the CLI reports as one line."""


# ----------------------------------------------------------------------------- helpers


@contextmanager
def named_path() -> Iterator[None]:
    """Around an open, read or write of a path named on the command line (an output file, the --db
    folder, an output folder): its OSError (missing folder, a file in the way, no permission) is the
    user's input, reported as CliError with the OSError's own message."""
    try:
        yield
    except OSError as exc:
        raise CliError(str(exc)) from exc


@contextmanager
def progress_bar(desc: str) -> Iterator:
    """A tqdm bar fed by ``(done, total)`` callbacks; total may be an estimate or None.

    The bar appears with the first callback, so an input refused before any work leaves only
    its one error line.
    """
    bar: tqdm | None = None

    def update(done: int, total: int | None) -> None:
        nonlocal bar
        if bar is None:
            bar = tqdm(desc=desc, unit="frame", dynamic_ncols=True, leave=False, file=sys.stderr)
        if total is not None and total != bar.total and total >= done:
            bar.total = total
        bar.update(done - bar.n)  # update() honours tqdm's mininterval; refresh() would redraw every frame

    try:
        yield update
    finally:
        if bar is not None:
            bar.close()


def open_data(args: argparse.Namespace) -> tuple[Store, DataDir]:
    data = DataDir(Path(args.db))
    with named_path():
        return open_store(data.db), data


def video_ref(store: Store, ref: str) -> Video:
    """A stored video by id, path or name; ingest it first if ``ref`` is an existing unknown path."""
    try:
        return store.get_video(ref)
    except StoreError as exc:
        hint = "" if "expected one" in str(exc) else f" (ingest it first: scenemark ingest {ref})"
        raise CliError(f"{exc}{hint}") from exc


def training_videos(store: Store, refs: list[str], all_anchored: bool) -> list[Video]:
    """The videos ``scenemark train`` trains on: those named (ids, paths or names, in order), or
    with ``all_anchored`` every stored video that has anchors (in id order)."""
    if all_anchored:
        if refs:
            raise CliError("train: give videos or --all-anchored, not both")
        found = [v for v in sorted(store.list_videos(), key=lambda v: v.id) if store.anchors(v.id)]
        if not found:
            raise CliError("train --all-anchored: no stored video has anchors; mark some, or import them "
                           "(scenemark anchors import VIDEO FILE)")
        return found
    if not refs:
        raise CliError("train: name a video (id, path or name), several, or --all-anchored")
    videos = [video_ref(store, ref) for ref in refs]
    ids = [v.id for v in videos]
    if len(set(ids)) != len(ids):
        twice = next(v for v in videos if ids.count(v.id) > 1)
        raise CliError(f"train: video {twice.id} ({twice.name}) is named twice")
    return videos


def predictions_of(store: Store, run_id: int, video: Video):
    """Run ``run_id``'s stored labels of ``video``, or CliError saying how to make them."""
    pred = store.predictions(run_id, video.id)
    if pred is None:
        raise CliError(f"run {run_id} has no predictions for video {video.id}; run: scenemark predict {run_id} {video.id}")
    return pred


def format_duration(frames: int, fps: float) -> str:
    seconds = frames / fps if fps else 0.0
    return f"{int(seconds // 60)}:{seconds % 60:05.2f}"


def anchor_set_of(store: Store, video: Video) -> AnchorSet:
    return AnchorSet(
        video=VideoInfo(video.name, video.frame_count, video.fps, video.fingerprint),
        categories=store.categories(),
        anchors=store.anchors(video.id),
        typical_frames=store.typical_frames(video.id),
    )


# ----------------------------------------------------------------------------- commands


def cmd_synth(args: argparse.Namespace) -> int:
    from .runs.demo import render_drives

    with named_path():
        paths = render_drives(Path(args.outdir), seed=args.seed, minutes=args.minutes)
    for part, files in paths.items():
        print(f"{part}: " + ", ".join(str(p) for p in files.values()))
    return 0


def cmd_ingest(args: argparse.Namespace) -> int:
    store, data = open_data(args)
    with store, progress_bar(f"decoding {Path(args.video).name}") as update:
        before = {v.id: v for v in store.list_videos()}
        result = ingest(
            store, data, args.video, fps=args.fps, trajectory=args.trajectory, anchors=args.anchors, progress=update
        )
    v = result.video
    changed = [old for old in before.values() if old.path == v.path and old.id != v.id]
    for old in changed:
        print(f"scenemark: warning: {v.path} changed on disk since it was ingested as video {old.id}; its new content "
              f"is video {v.id}. Video {old.id} keeps its anchors and frame cache; refer to each by id.", file=sys.stderr)
    print(
        f"video {v.id}: {v.name}, {v.frame_count} frames at {v.fps:g} fps ({format_duration(v.frame_count, v.fps)}), "
        f"{v.width}x{v.height}; cache {'built' if result.cache_built else 'reused'} at {result.cache.path}"
    )
    if args.trajectory:
        print(f"  trajectory: {result.trajectory_points} points")
    if args.anchors:
        print(f"  anchors: {result.anchors_imported}")
        for note in result.anchor_notes:
            print(f"  note: {note}")
    if args.estimate_trajectory and not args.trajectory:
        with open_store(data.db) as store:
            estimate_and_report(store, data, v, step=1, replace=False)
    return 0


def estimate_and_report(store: Store, data: DataDir, video: Video, step: int, replace: bool) -> None:
    from .runs.ingest import estimate_trajectory_for

    with progress_bar(f"visual odometry on {video.name}") as update:
        points, notes = estimate_trajectory_for(store, data, video, step=step, replace=replace, progress=update)
    print(f"  trajectory: {points} points estimated by visual odometry")
    for note in notes:
        print(f"  note: {note}")


def cmd_trajectory_estimate(args: argparse.Namespace) -> int:
    store, data = open_data(args)
    with store:
        estimate_and_report(store, data, video_ref(store, args.video), step=args.step, replace=args.replace)
    return 0


def cmd_features(args: argparse.Namespace) -> int:
    from .runs import pipeline

    if args.nice > 0:
        os.nice(args.nice)
    store, data = open_data(args)
    with store:
        video = video_ref(store, args.video)
        ahead = not args.frame_alone
        if pipeline.features_cached(data, video, ahead):
            print(f"video {video.id}: features already cached")
            return 0
        started = time.perf_counter()
        with progress_bar(f"features of {video.name}") as update:
            pipeline.video_features(data, video, progress=update, ahead=ahead)
    print(f"video {video.id}: features of {video.frame_count} frames {'with' if ahead else 'without'} the lane ahead "
          f"cached in {time.perf_counter() - started:.1f} s")
    return 0


def cmd_join(args: argparse.Namespace) -> int:
    from annotator.media.joined import write_manifest

    with named_path():
        manifest = write_manifest(args.output, args.clips, fps=args.fps)
    print(f"wrote {manifest}", file=sys.stderr)
    store, data = open_data(args)
    with store, progress_bar(f"decoding {manifest.name}") as update:
        result = ingest(store, data, manifest, progress=update)
        clips = store.clips(result.video.id)
    v = result.video
    print(f"video {v.id}: {v.name}, {v.frame_count} frames at {v.fps:g} fps from {len(clips)} clips; cuts recorded at frames "
          + ", ".join(str(c.start_frame) for c in clips[1:]))
    for c in clips:
        print(f"  {c.position + 1}. {c.name}: frames {c.start_frame}-{c.start_frame + c.frame_count - 1}")
    return 0


def cmd_videos(args: argparse.Namespace) -> int:
    store, _ = open_data(args)
    with store:
        videos = store.list_videos()
        if args.json:
            print(json.dumps([_video_json(store, v) for v in videos], indent=2))
            return 0
        if not videos:
            print("no videos yet: scenemark ingest VIDEO (or scenemark demo)")
            return 0
        print(f"{'id':>3}  {'name':<28} {'frames':>7} {'fps':>6} {'length':>9} {'size':>10} {'anchors':>7}  path")
        for v in videos:
            print(
                f"{v.id:>3}  {v.name[:28]:<28} {v.frame_count:>7} {v.fps:>6g} {format_duration(v.frame_count, v.fps):>9} "
                f"{f'{v.width}x{v.height}':>10} {len(store.anchors(v.id)):>7}  {v.path}"
            )
    return 0


def _video_json(store: Store, v: Video) -> dict:
    return {
        "id": v.id, "name": v.name, "path": v.path, "fingerprint": v.fingerprint, "fps": v.fps,
        "frames": v.frame_count, "width": v.width, "height": v.height, "kind": v.kind,
        "anchors": len(store.anchors(v.id)),
    }


def write_output(text: str, output: str | None) -> None:
    """``text`` to standard output (None or "-") or to the file ``output``."""
    if output in (None, "-"):
        sys.stdout.write(text)
    else:
        with named_path():
            Path(output).write_text(text, encoding="utf-8")
        print(f"wrote {output}", file=sys.stderr)


def cmd_anchors_export(args: argparse.Namespace) -> int:
    from annotator.formats.detection import export_anchors
    from annotator.formats.labelstudio import labelstudio_config

    store, _ = open_data(args)
    with store:
        video = video_ref(store, args.video)
        if args.format == "csv":
            text = anchors_to_csv(store.anchors(video.id))
        elif args.format == "json":
            text = anchor_set_to_json(anchor_set_of(store, video))
        else:
            text = export_anchors(anchor_set_of(store, video), args.format)
        if args.labelstudio_config:
            with named_path():
                Path(args.labelstudio_config).write_text(labelstudio_config(store.categories()), encoding="utf-8")
            print(f"wrote {args.labelstudio_config}", file=sys.stderr)
    write_output(text, args.output)
    return 0


def cmd_anchors_import(args: argparse.Namespace) -> int:
    store, _ = open_data(args)
    with store:
        video = video_ref(store, args.video)
        fmt = None if args.format == "auto" else args.format
        read = read_anchor_file(Path(args.file), store, video.frame_count, video.fingerprint, video.fps, fmt)
        n = import_anchors(store, video, read.imported, author=args.author)
    for note in read.notes:
        print(f"note: {note}", file=sys.stderr)
    print(f"video {video.id}: {n} anchors from {args.file} ({read.format})")
    return 0


def anchors_named(store: Store, video: Video, ref: str) -> list:
    """A video's anchor set for ``scenemark agreement``: ``stored`` (its anchors in the store),
    ``set:NAME`` (NAME's saved set) or an anchor file of any supported format (validated as an
    import is)."""
    if ref == "stored":
        return list(store.anchors(video.id))
    if ref.startswith("set:"):
        return list(store.anchor_set(video.id, ref[4:]).anchors)
    return list(read_anchor_file(Path(ref), store, video.frame_count, video.fingerprint, video.fps).imported.anchors)


def cmd_anchors_save_set(args: argparse.Namespace) -> int:
    store, _ = open_data(args)
    with store:
        video = video_ref(store, args.video)
        anchors = None
        if args.file:
            anchors = read_anchor_file(Path(args.file), store, video.frame_count, video.fingerprint, video.fps).imported.anchors
        saved = store.save_anchor_set(video.id, args.author, anchors)
    source = args.file or "the stored anchors"
    print(f"video {video.id}: {args.author}'s anchor set: {len(saved.anchors)} anchors from {source}")
    return 0


def cmd_anchors_sets(args: argparse.Namespace) -> int:
    store, _ = open_data(args)
    with store:
        video = video_ref(store, args.video)
        sets = store.anchor_sets(video.id)
    if not sets:
        print(f"video {video.id} ({video.name}): no anchor sets (scenemark anchors save-set {video.id} --author NAME)")
    for saved in sets:
        print(f"{saved.author}\t{len(saved.anchors)} anchors\tsaved {saved.saved_at}")
    return 0


def cmd_anchors_from_run(args: argparse.Namespace) -> int:
    from .runs import pipeline

    store, _ = open_data(args)
    with store:
        video = video_ref(store, args.video)
        anchors = pipeline.anchors_from_run(store, args.run, video.id, author=args.author, min_seconds=args.min_seconds,
                                            replace=args.replace)
    print(f"video {video.id}: {len(anchors)} anchors from run {args.run}'s labels (segments under {args.min_seconds:g} s "
          "merged; one undo step)")
    return 0


def cmd_anchors_use_set(args: argparse.Namespace) -> int:
    store, _ = open_data(args)
    with store:
        video = video_ref(store, args.video)
        chosen = store.anchor_set(video.id, args.name)
        store.replace_anchors(video.id, chosen.anchors, None, args.author)
    print(f"video {video.id}: the stored anchors are now {args.name}'s set ({len(chosen.anchors)} anchors; one undo step)")
    return 0


def parse_span(text: str, n_frames: int) -> tuple[int, int]:
    """``START:END`` (frames, inclusive) or ``all``."""
    if text == "all":
        return 0, n_frames - 1
    start, sep, end = text.partition(":")
    try:
        span = (int(start), int(end))
    except ValueError:
        raise CliError(f"--take-b {text!r}: expected START:END frames (inclusive) or all") from None
    if not sep or not 0 <= span[0] <= span[1] < n_frames:
        raise CliError(f"--take-b {text!r}: expected START:END with 0 <= START <= END < {n_frames}")
    return span


def cmd_agreement(args: argparse.Namespace) -> int:
    from annotator.method.agreement import anchor_agreement, merge_anchor_sets

    store, _ = open_data(args)
    with store:
        video = video_ref(store, args.video)
        a, b = anchors_named(store, video, args.a), anchors_named(store, video, args.b)
        codes = [c.code for c in store.categories()]
        tolerance = int(round(args.tolerance * video.fps))
        agreement = anchor_agreement(a, b, video.frame_count, codes, tolerance)
        merged = None
        if args.take_b:
            merged = merge_anchor_sets(a, b, video.frame_count, codes, [parse_span(t, video.frame_count) for t in args.take_b])
            if args.write:
                store.replace_anchors(video.id, merged, None, args.author)
    if args.write and merged is None:
        raise CliError("agreement --write stores a merge: say which spans to take from B with --take-b")
    if args.json:
        doc = {"video": video.id, "a": args.a, "b": args.b, "tolerance_seconds": args.tolerance, **agreement.as_dict()}
        if merged is not None:
            doc["merged"] = [[m.frame, m.label] for m in merged]
        print(json.dumps(doc, indent=1))
        return 0
    fmt = lambda x: "n/a" if x is None else f"{x:.3f}"  # noqa: E731
    print(f"video {video.id} ({video.name}): {args.a} against {args.b}")
    print(f"  per frame: {agreement.frames_compared} frames both label, {fmt(agreement.observed)} the same, "
          f"Cohen's kappa {fmt(agreement.kappa)}")
    print(f"  boundaries within ±{args.tolerance:g} s ({tolerance} frames): A {agreement.boundaries_a}, "
          f"B {agreement.boundaries_b}, matched {agreement.boundaries_matched}; precision "
          f"{fmt(agreement.boundary_precision)}, recall {fmt(agreement.boundary_recall)}, F1 {fmt(agreement.boundary_f1)}")
    print(f"  {len(agreement.spans)} spans disagree" + (":" if agreement.spans else ""))
    for span in agreement.spans:
        print(f"    {span.start}..{span.end} ({format_duration(span.start, video.fps)}, {span.frames} frames): "
              f"A {span.label_a or '-'}  B {span.label_b or '-'}")
    if merged is not None:
        what = "stored as the video's anchors (one undo step)" if args.write else "not stored (add --write)"
        print(f"  merged: {len(merged)} anchors, {what}: " + ", ".join(f"{m.frame} {m.label}" for m in merged))
    return 0


def cmd_predictions_export(args: argparse.Namespace) -> int:
    from annotator.formats.predictions import export_predictions

    store, _ = open_data(args)
    with store:
        video = video_ref(store, args.video)
        pred = predictions_of(store, args.run, video)
        text = export_predictions(
            args.format,
            frames=pred.frames,
            labels=list(pred.labels),
            codes=list(pred.codes),
            divergences=pred.divergences,
            confidence=pred.confidence,
            video=VideoInfo(video.name, video.frame_count, video.fps, video.fingerprint),
            categories=store.categories(),
            run_id=args.run,
        )
    write_output(text, args.output)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from .runs.demo import describe, prepare_demo

    check_serve_options(args)
    store, data = open_data(args)
    with store:
        results = prepare_demo(store, data, minutes=args.minutes, seed=args.seed)
        print(describe(results))
        if args.no_serve:
            return 0
        # Part I: the drive with the simulated driver's anchors already in place.
        return run_app(store, data, results[0].video, results[0].cache, args)


LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
PRESET_CHOICES = ("auto", "fast", "paper", "transfer")  # = "auto" + server.runs.pipeline.PRESETS, without importing torch to parse
DEFAULT_AUTHOR = "browser"


def check_serve_host(host: str, allow_remote: bool, share: bool = False) -> None:
    """Refuse a non-loopback ``host`` unless ``allow_remote`` or ``share``: viser has no login, so
    anyone who can reach the port sees and edits the data (``share`` puts a token login in front)."""
    if host not in LOOPBACK_HOSTS and not allow_remote and not share:
        raise CliError(
            f"--host {host}: expected a loopback address (127.0.0.1, localhost or ::1); anyone who can reach "
            "the port sees and edits the data, so pass --share (a token login in front) or --allow-remote "
            "(no login) to serve on another address"
        )


def check_serve_options(args: argparse.Namespace) -> None:
    """Refuse serve/demo options that do not go together, and load ``--tls`` (into ``args.tls_context``)
    before any slow work starts, so a bad certificate path is reported at once."""
    check_serve_host(args.host, args.allow_remote, args.share)
    if args.tls and not args.share:
        raise CliError(f"--tls {' '.join(args.tls)}: only with --share (the login proxy serves TLS; viser alone "
                       "does not): expected --share --tls CERT KEY")
    if args.share and args.author is not None:
        raise CliError(f"--author {args.author}: not with --share, where each edit is recorded under the name its "
                       "annotator logged in with (scenemark users add NAME)")
    args.tls_context = None
    if args.tls:
        from .share import tls_context

        args.tls_context = tls_context(*args.tls)


def warn_if_remote(args: argparse.Namespace) -> None:
    if args.host not in LOOPBACK_HOSTS:
        print(f"scenemark: warning: serving on {args.host}: anyone who can reach port {args.port} sees and edits "
              "these anchors (there is no login; --share adds one)", file=sys.stderr)


@dataclass
class Shared:
    """A --share login proxy and the identities it hands to the app."""

    front: "ShareServer"
    identities: "Identities"


def open_server(args: argparse.Namespace, data: DataDir) -> tuple["viser.ViserServer", Shared | None]:
    """The viser server for serve/demo: on ``--host``/``--port``, or with ``--share`` on a free
    loopback port behind the login proxy, which takes ``--host``/``--port``."""
    from .web.app import start_server

    if not args.share:
        warn_if_remote(args)
        return start_server(args.host, args.port), None
    from .share import ShareServer
    from .web.identity import Identities

    identities = Identities()
    server = start_server("127.0.0.1", 0, identities)
    try:
        front = ShareServer.start(data.db, identities.tickets, server.get_port(), args.host, args.port,
                                  getattr(args, "tls_context", None))
    except BaseException:
        server.stop()
        raise
    with open_store(data.db) as store:
        active = [u.name for u in store.users() if u.active]
    if args.host not in LOOPBACK_HOSTS and front.tls is None:
        print(f"scenemark: warning: sharing on {args.host} without --tls: tokens and anchors cross the network "
              "unencrypted", file=sys.stderr)
    print(f"scenemark: sharing at {front.url}/ behind a token login; {len(active)} active user"
          f"{'s' if len(active) != 1 else ''}" + (f" ({', '.join(active)})" if active else "") +
          f". Add one: scenemark users add NAME --url {front.url}", file=sys.stderr, flush=True)
    return server, Shared(front, identities)


def run_app(store: Store, data: DataDir, video: Video, cache, args: argparse.Namespace, server=None,
            shared: Shared | None = None) -> int:
    """Serve the annotator for ``video`` until Ctrl-C (on ``server`` if one is already running)."""
    from .web.app import AnnotatorApp, serve_forever

    if server is None:
        server, shared = open_server(args, data)
    try:
        app = AnnotatorApp.start(store, data, video, cache, host=args.host, port=args.port,
                                 author=args.author or DEFAULT_AUTHOR, server=server,
                                 identities=None if shared is None else shared.identities)
        url = app.url if shared is None else f"{shared.front.url}/ (log in with your ?token= URL)"
        print(f"video {video.id}: {video.name}, {video.frame_count} frames; annotator at {url} (Ctrl-C to stop)", flush=True)
        if app.prefetch is not None and app.prefetch.running():
            print("  computing the transfer features in the background, so the first Train press reads them "
                  f"(scenemark features {video.id})", flush=True)
        serve_forever(app)
    finally:
        if shared is not None:
            shared.front.stop()
    print("scenemark: stopped", file=sys.stderr)
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    from annotator.media.framecache import open_cache

    from .runs.ingest import load_or_build_cache
    from .web.app import page_progress

    check_serve_options(args)
    store, data = open_data(args)
    with store:
        try:
            video = store.get_video(args.video)
        except StoreError:
            if not Path(args.video).exists():
                raise CliError(f"{args.video}: expected a stored video id, name or path, or a video file or image folder to ingest") from None
            video = None
        cache = None if video is None else open_cache(data.cache, video.fingerprint)
        if cache is not None:
            return run_app(store, data, video, cache, args)
        # A new video, or one whose cache was removed: decode it while the page already shows progress.
        name = Path(args.video).name if video is None else video.name
        server, shared = open_server(args, data)
        shown = shared.front.url if shared is not None else (
            f"http://{'localhost' if args.host in LOOPBACK_HOSTS else args.host}:{server.get_port()}")
        print(f"decoding {name}; progress also at {shown}", file=sys.stderr, flush=True)
        try:
            with progress_bar(f"decoding {name}") as terminal, page_progress(server, f"Decoding {name}") as page:
                def update(done: int, total: int | None) -> None:
                    terminal(done, total)
                    page(done, total)

                if video is None:
                    result = ingest(store, data, args.video, fps=args.fps, progress=update)
                    video, cache = result.video, result.cache
                else:
                    cache, _ = load_or_build_cache(Path(video.path), data, video.fps if video.kind == "images" else None, update)
        except BaseException:
            server.stop()
            if shared is not None:
                shared.front.stop()
            raise
        return run_app(store, data, video, cache, args, server=server, shared=shared)


def login_base_url(url: str) -> str:
    """``--url`` of ``users add``: the address the team opens, without a path (the token is appended)."""
    from urllib.parse import urlsplit

    parts = urlsplit(url)
    try:
        port_ok = parts.port is None or parts.port > 0
    except ValueError:
        port_ok = False
    if parts.scheme not in ("http", "https") or not parts.hostname or parts.path not in ("", "/") or parts.query or not port_ok:
        raise CliError(f"--url {url}: expected http://HOST[:PORT] or https://HOST[:PORT], the address of scenemark serve --share")
    return f"{parts.scheme}://{parts.netloc}"


def cmd_users_add(args: argparse.Namespace) -> int:
    base = login_base_url(args.url)
    store, _ = open_data(args)
    with store:
        user, token = store.add_user(args.name)
    # The only time the token is shown: the store keeps its hash.
    print(f"user {user.name}: login URL (shown only now; the token is stored hashed): {base}/?token={token}")
    return 0


def cmd_users_list(args: argparse.Namespace) -> int:
    store, _ = open_data(args)
    with store:
        users = store.users()
    if not users:
        print("no users yet: scenemark users add NAME")
        return 0
    print(f"{'name':<24} {'status':<8} {'created':<29} token issued / revoked")
    for u in users:
        status = "active" if u.active else "revoked"
        print(f"{u.name:<24} {status:<8} {u.created_at:<29} {u.token_issued_at if u.active else u.revoked_at}")
    return 0


def cmd_users_revoke(args: argparse.Namespace) -> int:
    store, _ = open_data(args)
    with store:
        user = store.revoke_user(args.name)
    print(f"{user.name}: revoked at {user.revoked_at}; a shared server refuses the token from now on and closes "
          "pages open with it within seconds")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from .runs import pipeline

    store, data = open_data(args)
    with store:
        named = training_videos(store, args.video, args.all_anchored)
        # Of several named videos, those without anchors train nothing: they are labelled after.
        videos = [v for v in named if store.anchors(v.id)] if len(named) > 1 else named
        videos = videos or named[:1]  # none has anchors: the first one's error says so
        unanchored = [v for v in named if v not in videos]
        for v in unanchored:
            print(f"video {v.id} ({v.name}) has no anchors: not trained on; it is labelled by the run", file=sys.stderr)
        video = videos[0]
        choice = pipeline.resolve_preset(args.preset)
        if args.preset == pipeline.AUTO_PRESET:
            print(f"preset auto: {choice.preset} ({choice.reason})", file=sys.stderr)
        preset = choice.preset
        settings = pipeline.parse_settings(preset, args.set)
        config = pipeline.train_config_for(preset, video.fps, **{"steps": args.steps, "seed": args.seed, **settings})
        profile = pipeline.profile_config_for(preset, rule=args.rule, smooth_seconds=args.smooth)
        run = pipeline.create_training_run(store, videos if len(videos) > 1 else video, preset, config, profile)
        steps = getattr(config, "steps", 0)  # a transfer run trains no network
        work = f"{steps} steps" if steps else "features once per video, then a fit in seconds"
        on = f"video {video.id} ({video.name})" if len(videos) == 1 else \
            f"{len(videos)} videos ({', '.join(f'{v.id} {v.name}' for v in videos)})"
        print(f"run {run.id}: training {preset} preset on {on}, {work}, "
              f"labelling by {profile.rule}" + (f" smoothed over {profile.smooth_seconds:g} s" if profile.smooth_seconds else ""),
              file=sys.stderr)
        bar = tqdm(total=steps, desc=f"run {run.id} training", unit="step", dynamic_ncols=True, file=sys.stderr)

        def on_step(step: int, total: int, loss: float, eta_s: float) -> None:
            bar.set_postfix(loss=f"{loss:.3f}", eta=f"{eta_s:.0f}s", refresh=False)
            bar.update(step - bar.n)

        def on_stage(name: str) -> None:  # "training", "embedding" …; a transfer run: "features", "fitting" …
            bar.set_description_str(f"run {run.id} {name}", refresh=False)

        def on_frames(done: int, total: int) -> None:
            if bar.unit != "frame" or bar.total != total:  # a new pass over the frames: restart the bar once
                bar.unit = "frame"  # before the reset, which redraws the bar
                bar.reset(total=total)
            bar.update(done - bar.n)

        try:
            outcome = pipeline.execute_run(store, data, run.id, pipeline.RunHooks(on_step, on_frames, stage=on_stage))
        finally:
            bar.close()
        if outcome.run.status == "done" and unanchored:
            with progress_bar("embedding") as update:
                for v in unanchored:
                    labels = pipeline.predict_video(store, data, run.id, v.id, progress=update)
                    print(f"run {run.id} on video {v.id} ({v.name}): {len(labels)} frames labelled", file=sys.stderr)
    if outcome.run.status == "cancelled":
        print(f"run {run.id}: cancelled")
        return 1
    m = outcome.run.metrics or {}
    acc = m.get("training_video", {}).get("strict_accuracy")
    print(f"run {run.id}: done in {m.get('train_seconds', 0):.0f} s training; accuracy vs anchors' reference labels "
          f"{acc:.1%}" if acc is not None else f"run {run.id}: done")
    print(run.id)
    return 0


def drive_paths(paths: list[str]) -> list[Path]:
    """The drives ``scenemark label`` labels: each named file, and of each named folder, the folder
    itself when it holds images (an image folder is one drive), else its video files and the drives
    of its subfolders, by name. A name that does not exist is kept: ingest reports it."""
    from annotator.media.video import IMAGE_EXTENSIONS, VIDEO_EXTENSIONS

    out: list[Path] = []
    for path in map(Path, paths):
        if not path.is_dir():
            out.append(path)
            continue
        entries = sorted(e for e in path.iterdir() if not e.name.startswith("."))
        if any(e.is_file() and e.suffix.lower() in IMAGE_EXTENSIONS for e in entries):
            out.append(path)
            continue
        out += [e for e in entries if e.is_file() and e.suffix.lower() in VIDEO_EXTENSIONS]
        out += drive_paths([str(e) for e in entries if e.is_dir()])
    return out


def cmd_label(args: argparse.Namespace) -> int:
    from .runs import fleet

    drives = drive_paths(args.paths)
    if not drives:
        raise CliError(f"label: no video files or image folders in {', '.join(args.paths)}")
    if args.ray is not False:
        fleet.ray_module()  # says how to install it before anything else happens
    store, data = open_data(args)
    with store:
        overall = tqdm(total=len(drives), desc=f"run {args.run} labelling", unit="video", dynamic_ncols=True, file=sys.stderr)

        def said(outcome: fleet.DriveOutcome) -> None:
            if outcome.error is not None:
                overall.write(f"{outcome.path}: skipped: {outcome.error}", file=sys.stderr)
            else:
                counts = ", ".join(f"{c} {n}" for c, n in outcome.counts.items())
                overall.write(f"video {outcome.video_id} ({outcome.name}): {outcome.frames} frames labelled: {counts}",
                              file=sys.stdout)
            overall.update(1)

        try:
            outcomes = fleet.label_drives(store, data, args.run, drives, fps=args.fps, ray_address=args.ray, on_outcome=said)
        finally:
            overall.close()
    failed = [f"{o.path}: {o.error}" for o in outcomes if o.error is not None]
    if failed:
        print(f"scenemark: {len(failed)} of {len(drives)} drives not labelled:\n  " + "\n  ".join(failed), file=sys.stderr)
        return 1
    return 0


def cmd_predict(args: argparse.Namespace) -> int:
    from .runs import pipeline

    if args.online:
        return cmd_predict_online(args)
    store, data = open_data(args)
    with store, progress_bar("embedding") as update:
        video = video_ref(store, args.video)
        labels = pipeline.predict_video(store, data, args.run, video.id, progress=update)
    counts = {code: int((labels == i).sum()) for i, code in enumerate(pipeline.load_profiles(pipeline.profiles_path(data, args.run)).codes)}
    print(f"run {args.run} on video {video.id} ({video.name}): {len(labels)} frames labelled " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    return 0


def cmd_predict_online(args: argparse.Namespace) -> int:
    """Label frames as they are decoded from a file or camera; one line (or JSON object) per frame."""
    import time

    from annotator.media.video import open_source
    from annotator.method.labelling import smoothing_window
    from annotator.method.online import label_stream, model_frames_of, stream_frames_of, summarize

    from .runs import pipeline

    store, data = open_data(args)
    with store:
        labeler, codes, smooth_seconds = pipeline.online_labeler(store, data, args.run)
        training_fps = store.get_video(store.get_run(args.run).video_id).fps
    # A transfer run tracks the car's motion too: each model frame comes with its odometry frame.
    frames = (stream_frames_of if labeler.needs_motion else model_frames_of)(args.video, fps=args.fps)
    # The run's smoothing window in this source's frames (a camera's rate is unknown: --fps,
    # else the training video's); labels then come window // 2 frames late (a transfer run's a
    # little later: it waits for the motion around each frame).
    fps = args.fps or (training_fps if str(args.video).strip().isdigit() else open_source(args.video).fps)
    window = smoothing_window(smooth_seconds, fps)
    stream = labeler.stream(fps, window)
    if args.max_frames is not None:
        import itertools

        frames = itertools.islice(frames, args.max_frames)
    results = []
    start = time.perf_counter()
    for r in label_stream(stream, frames):
        results.append(r)
        if args.json:
            print(json.dumps({"frame": r.frame, "label": codes[r.label], "latency_ms": round(r.label_ms, 2),
                              "divergences": {c: round(float(d), 6) for c, d in zip(codes, r.divergences)}}), flush=True)
        else:
            print(f"{r.frame:>7} {codes[r.label]:<6} {r.label_ms:7.1f} ms", flush=True)
    s = summarize(results, time.perf_counter() - start)
    print(f"run {args.run}: {s.frames} frames online at {s.fps:.1f} frames/s; latency p50 {s.label_ms_p50:.1f} ms, "
          f"p95 {s.label_ms_p95:.1f} ms (decode wait p50 {s.wait_ms_p50:.1f} ms)", file=sys.stderr)
    return 0


def cmd_suggest(args: argparse.Namespace) -> int:
    from annotator.method.suggestions import JUMP_WINDOW_SECONDS, driver_lag, suggest_anchors

    store, data = open_data(args)
    with store:
        video = video_ref(store, args.video)
        pred = predictions_of(store, args.run, video)
        window = int(round(args.window * video.fps))
        anchors = store.anchors(video.id)
        z = None
        if not args.labels_only:
            from server.runs.pipeline import embeddings_path

            import numpy as np

            try:  # the run's embeddings of the video: their jumps are suggestions too
                z = np.load(embeddings_path(data, args.run, video.id))
            except (OSError, ValueError) as exc:
                print(f"run {args.run} has no readable embeddings of video {video.id} ({exc}): suggesting from its "
                      "label changes only", file=sys.stderr)
        suggestions = suggest_anchors(pred.label_index, anchors, list(pred.codes), window=window,
                                      min_frames=max(1, int(round(args.min_seconds * video.fps))), z=z,
                                      jump_window=max(1, int(round(JUMP_WINDOW_SECONDS * video.fps))),
                                      divergences=pred.divergences)
        if args.restore:
            restored = store.restore_suggestions(args.run, video.id)
            print(f"offering again the {restored} suggestions of run {args.run} dismissed on video {video.id}", file=sys.stderr)
        for frame in args.dismiss or ():
            at = [s for s in suggestions if s.frame == frame]
            if not at:
                raise CliError(f"--dismiss {frame}: run {args.run} suggests no anchor at frame {frame} of video {video.id} "
                               f"(expected one of: {', '.join(str(s.frame) for s in suggestions) or 'none'})")
            for s in at:
                store.dismiss_suggestion(args.run, video.id, s.frame, s.kind, args.author)
        dismissed = store.dismissed_suggestions(args.run, video.id)
        suggestions = [s for s in suggestions if (s.frame, s.kind) not in dismissed]
        lag, matched = driver_lag(pred.label_index, anchors, int(round(video.fps)))
        if args.accept:
            adds = [Anchor(s.frame, s.label) for s in suggestions if s.kind == "add"]
            if adds:
                store.replace_anchors(video.id, sorted([*anchors, *adds]), None, args.author)
    if args.json:
        print(json.dumps([{"frame": s.frame, "label": s.label, "kind": s.kind} for s in suggestions]))
        return 0
    for s in suggestions:
        what = "add an anchor" if s.kind == "add" else "check the anchor"
        print(f"{s.frame}\t{format_duration(s.frame, video.fps)}\t{what}\t{s.label}")
    adds = sum(s.kind == "add" for s in suggestions)
    note = f"; the {adds} added as anchors (one undo step)" if args.accept and adds else ""
    print(f"run {args.run} on video {video.id}: {adds} changes without an anchor within ±{args.window:g} s, "
          f"{len(suggestions) - adds} anchors on no predicted change{note}", file=sys.stderr)
    if lag is not None:
        print(f"the driver's lag: anchors lie a median {lag / video.fps:+.2f} s from the run's nearest change "
              f"({matched} anchors with one within 1 s)", file=sys.stderr)
    return 0


def cmd_verdicts(args: argparse.Namespace) -> int:
    from itertools import combinations

    from annotator.method.agreement import verdict_agreement

    store, _ = open_data(args)
    with store:
        video = video_ref(store, args.video)
        rows = store.reviewer_verdicts(args.run, video.id)
    by_reviewer: dict[str, dict] = {}
    for v in rows:
        by_reviewer.setdefault(v.author, {})[(v.start_frame, v.end_frame)] = v.verdict
    pairs = {f"{a} / {b}": verdict_agreement(by_reviewer[a], by_reviewer[b]) for a, b in combinations(sorted(by_reviewer), 2)}
    if args.json:
        print(json.dumps({"run": args.run, "video": video.id,
                          "reviewers": {r: [[s, e, v] for (s, e), v in sorted(d.items())] for r, d in by_reviewer.items()},
                          "agreement": {k: a.as_dict() for k, a in pairs.items()}}, indent=1))
        return 0
    if not by_reviewer:
        print(f"run {args.run} on video {video.id} ({video.name}): no verdicts yet")
    for reviewer, spans in sorted(by_reviewer.items()):
        fn = sum(v == "FN" for v in spans.values())
        print(f"{reviewer}: {len(spans)} spans judged, FN {fn}, AG {len(spans) - fn}")
    for name, a in pairs.items():
        kappa = "n/a" if a.kappa is None else f"{a.kappa:.2f}"
        print(f"{name}: {a.both} spans judged by both, {a.same} alike, Cohen's kappa {kappa}; judged by one only: "
              f"{a.only_a} / {a.only_b}" + "".join(f"\n  {s}..{e}: {x} / {y}" for s, e, x, y in a.differing))
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from .runs import pipeline

    store, data = open_data(args)
    with store:
        video_id = video_ref(store, args.video).id if args.video else None
        result = pipeline.report(store, data, args.run, video_id)
    if args.json:
        print(pipeline.dumps(result))
    else:
        print(format_report(result))
    return 0


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f} %"


def confidence_lines(c: dict | None) -> list[str]:
    """The report's confidence lines (none for a run without a calibration)."""
    if c is None:
        return ["  confidence: none stored (a run from before calibrated confidence, or too few anchors to hold out)"]
    cal = c["calibration"]
    lines = [f"  confidence: mean {c['mean']:.0%}" + ("" if cal is None else
             f" (calibrated on {cal['held_out_frames']} frames of the training video, each labelled with its anchor "
             f"segment left out: {cal['held_out_accuracy']:.0%} right)")]
    found = c["mismatches_found"].get("0.2", {})
    if found.get("doubt") is not None:
        lines.append(f"  the 20 % least sure frames hold {found['doubt']:.0%} of the mismatches with the reference "
                     f"(the first 20 % in frame order: {found['frame_order']:.0%}); AUROC {c['mismatch_auroc']:.2f}")
    return lines


def format_report(r: dict) -> str:
    """Table I, accuracy, confusion and S̃ as plain text."""
    codes = r["categories"]
    t = r["table_one"]
    lines = [
        f"run {r['run']} on video {r['video']['id']} ({r['video']['name']}, {r['video']['frames']} frames"
        f"{', training video' if r['training_video'] else ''})",
        "  " + "   ".join(f"{k} {_pct(t[f'{k.lower()}_pct'])}" for k in ("TP", "AG", "FN", "Unreviewed")),
        f"  strict accuracy vs reference labels: {r['strict_accuracy']:.2%}" if r["strict_accuracy"] is not None else "  no reference labels",
        "  confusion (rows = reference, columns = predicted):",
        "        " + "".join(f"{c:>8}" for c in codes),
    ]
    for code, row in zip(codes, r["confusion"]["matrix"]):
        lines.append(f"  {code:>6}" + "".join(f"{v:>8}" for v in row))
    lines += confidence_lines(r.get("confidence"))
    lines.append("  S~ (mean pairwise similarity between reference groups):")
    lines.append("        " + "".join(f"{c:>8}" for c in codes))
    for code, row in zip(codes, r["s_tilde"]):
        lines.append(f"  {code:>6}" + "".join(f"{'-' if v is None else f'{v:.3f}':>8}" for v in row))
    return "\n".join(lines)


# ----------------------------------------------------------------------------- parser


def add_serve_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1, this machine only)")
    p.add_argument("--port", type=int, default=8080,
                   help="port (default 8080; without --share a busy port is replaced by the next free one)")
    p.add_argument("--allow-remote", action="store_true", help="allow a non-loopback --host without --share (there is no login)")
    p.add_argument("--share", action="store_true",
                   help="a token login in front (scenemark users add NAME); viser listens on loopback only and "
                        "--host/--port are the login's; each edit is recorded under the logged-in name")
    p.add_argument("--tls", nargs=2, metavar=("CERT", "KEY"), help="with --share: serve HTTPS with this PEM certificate and key")
    p.add_argument("--author", help=f"author recorded with the edits (default {DEFAULT_AUTHOR}; not with --share)")


def build_parser() -> argparse.ArgumentParser:
    db_help = f"SQLite database (default {DEFAULT_DB}); caches and runs live beside it"
    top = argparse.ArgumentParser(add_help=False)
    top.add_argument("--db", default=str(DEFAULT_DB), help=db_help)
    # On a subcommand --db has no default of its own: one there would override a --db given before
    # the subcommand's name (`scenemark --db X videos`), which argparse would otherwise drop silently.
    db = argparse.ArgumentParser(add_help=False)
    db.add_argument("--db", default=argparse.SUPPRESS, help=db_help)

    parser = argparse.ArgumentParser(prog="scenemark", description=__doc__.splitlines()[0], parents=[top])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("demo", parents=[db], help="generate and ingest the synthetic demo drives")
    p.add_argument("--minutes", type=float, default=3.0, help="length of each demo drive (default 3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-serve", action="store_true", help="prepare the demo only; do not open the annotator")
    add_serve_options(p)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("serve", parents=[db], help="annotate a video in the browser (ingests it first if new)")
    p.add_argument("video", help="stored video id, name or path, or a new video file or image folder")
    p.add_argument("--fps", type=float, help="frame rate for a new image folder (default 10)")
    add_serve_options(p)
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("synth", parents=[db], help="render synthetic drives (video, truth, trajectory, anchors)")
    p.add_argument("outdir")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--minutes", type=float, default=3.0, help="length of each drive (default 3)")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("ingest", parents=[db], help="decode a video or image folder into the store and frame cache")
    p.add_argument("video", help="video file or folder of images")
    p.add_argument("--fps", type=float, help="frame rate (needed for image folders; default 10)")
    p.add_argument("--trajectory", help="CSV frame,x,y (metres) or frame,lat,lon")
    p.add_argument("--anchors", help="anchor file (scenemark JSON/CSV, Label Studio, CVAT, VIA 3 or [frame, label] pairs JSON)")
    p.add_argument("--estimate-trajectory", action="store_true",
                   help="without --trajectory: estimate a track by visual odometry (scale unknown)")
    p.set_defaults(func=cmd_ingest)

    p = sub.add_parser("trajectory", parents=[db], help="estimate a video's trajectory from the video itself")
    tsub = p.add_subparsers(dest="trajectory_command", required=True, metavar="ACTION")
    t = tsub.add_parser("estimate", parents=[db], help="monocular visual odometry; scale unknown")
    t.add_argument("video", help="video id, path or name")
    t.add_argument("--step", type=int, default=1, help="use every N-th frame (the rest interpolated; default 1)")
    t.add_argument("--replace", action="store_true", help="overwrite an imported (GPS or x/y) trajectory")
    t.set_defaults(func=cmd_trajectory_estimate)

    p = sub.add_parser("features", parents=[db],
                       help="compute and cache a video's transfer features now, so the first Train press takes seconds")
    p.add_argument("video", help="video id, path or name")
    p.add_argument("--frame-alone", action="store_true",
                   help="only the frame's features, not the lane ahead's (for runs with --set ahead_weight=0)")
    p.add_argument("--nice", type=int, default=0, help="raise this process's niceness by N (yield to the UI)")
    p.set_defaults(func=cmd_features)

    p = sub.add_parser("join", parents=[db], help="join clips, in the order given, into one project video and ingest it")
    p.add_argument("output", help="the join manifest to write (NAME.join.json); the project video's name is NAME")
    p.add_argument("clips", nargs="+", help="video files or image folders, in order")
    p.add_argument("--fps", type=float, help="frame rate of the joined video (needed when all clips are image folders)")
    p.set_defaults(func=cmd_join)

    p = sub.add_parser("videos", parents=[db], help="list stored videos")
    p.add_argument("--json", action="store_true", help="one JSON array")
    p.set_defaults(func=cmd_videos)

    p = sub.add_parser("anchors", parents=[db], help="export or import anchor sets")
    asub = p.add_subparsers(dest="anchors_command", required=True, metavar="ACTION")
    e = asub.add_parser("export", parents=[db], help="write a video's anchors as JSON or CSV")
    e.add_argument("video", help="video id, path or name")
    e.add_argument("--format", choices=["json", "csv", "labelstudio", "cvat", "via"], default="json",
                   help="scenemark json/csv, Label Studio TimelineLabels, CVAT tags or VIA 3 CSV (docs/formats.md)")
    e.add_argument("-o", "--output", help="file to write (default: standard output)")
    e.add_argument("--labelstudio-config", metavar="FILE", help="also write the Label Studio labeling config (XML)")
    e.set_defaults(func=cmd_anchors_export)
    i = asub.add_parser("import", parents=[db], help="replace a video's anchors by a file's (all or nothing)")
    i.add_argument("video", help="video id, path or name")
    i.add_argument("file", help="scenemark JSON or CSV, Label Studio JSON, CVAT JSON, VIA 3 CSV or [frame, label] pairs JSON")
    i.add_argument("--format", choices=["auto", *DETECTABLE_FORMATS],
                   default="auto", help="the file's format (default: detect it)")
    i.add_argument("--author", default="cli")
    i.set_defaults(func=cmd_anchors_import)
    k = asub.add_parser("save-set", parents=[db], help="keep an annotator's own anchor set of a video")
    k.add_argument("video", help="video id, path or name")
    k.add_argument("--author", required=True, help="whose set (on a project with annotators: one of them)")
    k.add_argument("--file", help="the set from this anchor file (default: the video's stored anchors now)")
    k.set_defaults(func=cmd_anchors_save_set)
    k = asub.add_parser("sets", parents=[db], help="list the annotators' anchor sets of a video")
    k.add_argument("video", help="video id, path or name")
    k.set_defaults(func=cmd_anchors_sets)
    k = asub.add_parser("from-run", parents=[db], help="pre-annotate a video: an anchor at each segment a run predicted")
    k.add_argument("video", help="video id, path or name")
    k.add_argument("run", type=int, help="a finished run that has labelled the video")
    k.add_argument("--min-seconds", type=float, default=1.0, help="shorter predicted segments join a neighbour (default 1)")
    k.add_argument("--replace", action="store_true", help="replace the video's anchors (default: only a video without any)")
    k.add_argument("--author", default="cli", help="author recorded with the anchors")
    k.set_defaults(func=cmd_anchors_from_run)
    k = asub.add_parser("use-set", parents=[db], help="make an annotator's set the video's stored anchors (one undo step)")
    k.add_argument("video", help="video id, path or name")
    k.add_argument("name", help="the annotator whose set it is")
    k.add_argument("--author", default="cli", help="author recorded with the change")
    k.set_defaults(func=cmd_anchors_use_set)

    p = sub.add_parser("agreement", parents=[db], help="how far two anchor sets of a video agree, and a merge of them")
    p.add_argument("video", help="video id, path or name")
    p.add_argument("a", help="set A (the reference): 'stored' (the video's anchors), 'set:NAME' (NAME's anchor set) "
                             "or an anchor file")
    p.add_argument("b", help="set B: 'stored', 'set:NAME' or an anchor file")
    p.add_argument("--tolerance", type=float, default=0.5, metavar="SECONDS",
                   help="a boundary of one set matches one of the other this close (default 0.5 s)")
    p.add_argument("--take-b", action="append", default=[], metavar="START:END",
                   help="merge: B's labels over these frames (inclusive; or 'all'), A's elsewhere")
    p.add_argument("--write", action="store_true", help="store the merge as the video's anchors (one undo step)")
    p.add_argument("--author", default="cli", help="author recorded with a stored merge")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_agreement)

    p = sub.add_parser("predictions", parents=[db], help="export a run's per-frame labels")
    psub = p.add_subparsers(dest="predictions_command", required=True, metavar="ACTION")
    e = psub.add_parser("export", parents=[db], help="write a run's labels of a video")
    e.add_argument("run", type=int)
    e.add_argument("video", help="video id, path or name")
    e.add_argument("--format", choices=["csv", "labelstudio", "cvat", "via"], default="csv",
                   help="per-frame CSV with divergences, or ranges in Label Studio, CVAT or VIA 3 form")
    e.add_argument("-o", "--output", help="file to write (default: standard output)")
    e.set_defaults(func=cmd_predictions_export)

    p = sub.add_parser("users", parents=[db], help="annotators who may log in to a shared server (serve --share)")
    usub = p.add_subparsers(dest="users_command", required=True, metavar="ACTION")
    u = usub.add_parser("add", parents=[db], help="add an annotator and print their login URL with its token (once)")
    u.add_argument("name", help="the name recorded on their edits")
    u.add_argument("--url", default="http://localhost:8080",
                   help="the shared server's address, put in front of ?token= (default http://localhost:8080)")
    u.set_defaults(func=cmd_users_add)
    u = usub.add_parser("list", parents=[db], help="list annotators (never their tokens)")
    u.set_defaults(func=cmd_users_list)
    u = usub.add_parser("revoke", parents=[db], help="stop an annotator's token from logging in")
    u.add_argument("name")
    u.set_defaults(func=cmd_users_revoke)

    p = sub.add_parser("train", parents=[db], help="train a run from the anchors of one video or several and label them")
    p.add_argument("video", nargs="*", help="video id, path or name; several: one run from all their anchors (transfer)")
    p.add_argument("--all-anchored", action="store_true", help="train on every stored video that has anchors")
    p.add_argument("--preset", choices=PRESET_CHOICES, default="auto",
                   help="fast or paper: an encoder trained on the anchors; transfer: a frozen ImageNet backbone and the "
                        "odometry's motion, fitted in seconds; auto (default): fast on a GPU or a CPU with AMX, else "
                        "transfer, or $SCENEMARK_PRESET (README: what each costs and scores)")
    p.add_argument("--steps", type=int, help="training steps (default: the preset's)")
    p.add_argument("--seed", type=int)
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="any other field of the preset's config, e.g. --set motion_gate=2 (transfer: no gate) or "
                        "--set lr=0.0005; an unknown field lists the preset's")
    # labelling.RULES, written out so that building the parser does not import torch (tested equal)
    p.add_argument("--rule", choices=["ds_scp", "centroid", "calibrated"],
                   help="labelling rule: the paper's DS/SCP JS-D, the nearest class centroid, or the centroids' cosines "
                        "through a softmax fitted on the training frames (default: the preset's)")
    p.add_argument("--smooth", type=float, metavar="SECONDS",
                   help="average the per-category scores over a centred window this long; 0 = per frame (default: the preset's)")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("label", parents=[db], help="label many drives with a finished run (ingesting what is new)")
    p.add_argument("run", type=int)
    p.add_argument("paths", nargs="+", metavar="PATH",
                   help="video files, image folders, or folders of drives (their videos and image folders)")
    p.add_argument("--fps", type=float, help="frame rate of image folders (default: 10)")
    p.add_argument("--ray", nargs="?", const=None, default=False, metavar="ADDRESS",
                   help="one Ray task per drive: on a local Ray cluster, or the cluster at ADDRESS (ray://host:10001 "
                        "or host:6379); needs the cluster extra: pip install -e \".[cluster]\"")
    p.set_defaults(func=cmd_label)

    p = sub.add_parser("predict", parents=[db], help="label every frame of a video with a finished run")
    p.add_argument("run", type=int)
    p.add_argument("video", help="video id, path or name; with --online: a video file, image folder or camera index")
    p.add_argument("--online", action="store_true", help="label frames as they are decoded, printing each with its latency")
    p.add_argument("--json", action="store_true", help="with --online: one JSON object per frame")
    p.add_argument("--fps", type=float, help="with --online: frame rate of an image folder")
    p.add_argument("--max-frames", type=int, help="with --online: stop after this many frames")
    p.set_defaults(func=cmd_predict)

    p = sub.add_parser("suggest", parents=[db], help="anchors a run's labels suggest: changes without one, anchors on no change")
    p.add_argument("run", type=int)
    p.add_argument("video", help="video id, path or name")
    p.add_argument("--window", type=float, default=NEAR_SECONDS, metavar="SECONDS",
                   help=f"an anchor this close covers a change ({NEAR_SECONDS:g})")
    p.add_argument("--min-seconds", type=float, default=SUGGEST_MIN_SECONDS,
                   help=f"shorter predicted segments are no change ({SUGGEST_MIN_SECONDS:g}; bench/review.py chose it)")
    p.add_argument("--labels-only", action="store_true",
                   help="only the run's label changes, not the jumps in its embeddings of the video")
    p.add_argument("--accept", action="store_true", help="add every suggested anchor (one undo step)")
    p.add_argument("--dismiss", type=int, action="append", metavar="FRAME",
                   help="dismiss the suggestion at FRAME for this run: not offered again, here or in the page (repeatable)")
    p.add_argument("--restore", action="store_true", help="offer this run's dismissed suggestions again")
    p.add_argument("--author", default="cli", help="author recorded with accepted anchors and dismissals")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_suggest)

    p = sub.add_parser("verdicts", parents=[db], help="each reviewer's FN/AG verdicts of a run on a video and their agreement")
    p.add_argument("run", type=int)
    p.add_argument("video", help="video id, path or name")
    p.add_argument("--json", action="store_true", help="one JSON object")
    p.set_defaults(func=cmd_verdicts)

    p = sub.add_parser("report", parents=[db], help="TP/AG/FN, accuracy, confusion and S~ of a run on a video")
    p.add_argument("run", type=int)
    p.add_argument("video", nargs="?", help="video id, path or name (default: the training video)")
    p.add_argument("--json", action="store_true", help="one JSON object")
    p.set_defaults(func=cmd_report)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``scenemark`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except UserError as exc:  # bad input, missing file, unknown video …; anything else shows its traceback
        print(f"scenemark: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("scenemark: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
