"""The ``scenemark`` command line: the same operations the web app offers, on the same store.

Errors a user can cause (bad file, unknown video, out-of-range frame …) exit with status 1 and one
line ``scenemark: error: …``; anything else is a bug and shows its traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Sequence

from tqdm import tqdm

from annotator.interchange import AnchorSet, VideoInfo, anchor_set_to_json, anchors_to_csv
from store import Store, Video, open_store

from .ingest import import_anchors, ingest, read_anchor_file
from .paths import DEFAULT_DB, DataDir


class CliError(ValueError):
    """A user error the CLI reports as one line."""


# ----------------------------------------------------------------------------- helpers


@contextmanager
def progress_bar(desc: str) -> Iterator:
    """A tqdm bar fed by ``(done, total)`` callbacks; total may be an estimate or None."""
    bar = tqdm(desc=desc, unit="frame", dynamic_ncols=True, leave=False, file=sys.stderr)

    def update(done: int, total: int | None) -> None:
        if total is not None and total != bar.total and total >= done:
            bar.total = total
        bar.n = done
        bar.refresh()

    try:
        yield update
    finally:
        bar.close()


def open_data(args: argparse.Namespace) -> tuple[Store, DataDir]:
    data = DataDir(Path(args.db))
    return open_store(data.db), data


def video_ref(store: Store, ref: str) -> Video:
    """A stored video by id, path or name; ingest it first if ``ref`` is an existing unknown path."""
    try:
        return store.get_video(ref)
    except ValueError as exc:
        raise CliError(f"{exc} (ingest it first: scenemark ingest {ref})") from exc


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
    from annotator.synth import generate_demo

    with progress_bar("rendering") as update:
        paths = generate_demo(Path(args.outdir), seed=args.seed, minutes=args.minutes, progress=update)
    for name, path in paths.items():
        print(f"{name}: {path}")
    return 0


def cmd_ingest(args: argparse.Namespace) -> int:
    store, data = open_data(args)
    with store, progress_bar(f"decoding {Path(args.video).name}") as update:
        result = ingest(
            store, data, args.video, fps=args.fps, trajectory=args.trajectory, anchors=args.anchors, progress=update
        )
    v = result.video
    print(
        f"video {v.id}: {v.name}, {v.frame_count} frames at {v.fps:g} fps ({format_duration(v.frame_count, v.fps)}), "
        f"{v.width}x{v.height}; cache {'built' if result.cache_built else 'reused'} at {result.cache.path}"
    )
    if args.trajectory:
        print(f"  trajectory: {result.trajectory_points} points")
    if args.anchors:
        print(f"  anchors: {result.anchors_imported}")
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


def cmd_anchors_export(args: argparse.Namespace) -> int:
    store, _ = open_data(args)
    with store:
        video = video_ref(store, args.video)
        if args.format == "csv":
            text = anchors_to_csv(store.anchors(video.id))
        else:
            text = anchor_set_to_json(anchor_set_of(store, video))
    if args.output in (None, "-"):
        sys.stdout.write(text)
    else:
        Path(args.output).write_text(text, encoding="utf-8")
        print(f"wrote {args.output}", file=sys.stderr)
    return 0


def cmd_anchors_import(args: argparse.Namespace) -> int:
    store, _ = open_data(args)
    with store:
        video = video_ref(store, args.video)
        imported = read_anchor_file(Path(args.file), store, video.frame_count, video.fingerprint)
        n = import_anchors(store, video, imported, author=args.author)
    print(f"video {video.id}: {n} anchors from {args.file}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from .demo import prepare_demo

    store, data = open_data(args)
    with store:
        summary = prepare_demo(store, data, minutes=args.minutes, seed=args.seed)
    print(summary)
    return 0


# ----------------------------------------------------------------------------- parser


def build_parser() -> argparse.ArgumentParser:
    db = argparse.ArgumentParser(add_help=False)
    db.add_argument("--db", default=str(DEFAULT_DB), help=f"SQLite database (default {DEFAULT_DB}); caches and runs live beside it")

    parser = argparse.ArgumentParser(prog="scenemark", description=__doc__.splitlines()[0], parents=[db])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("demo", parents=[db], help="generate and ingest the synthetic demo drives")
    p.add_argument("--minutes", type=float, default=3.0, help="length of each demo drive (default 3)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("synth", parents=[db], help="render synthetic drives (video, truth, trajectory, anchors)")
    p.add_argument("outdir")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--minutes", type=float, default=3.0, help="length of each drive (default 3)")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("ingest", parents=[db], help="decode a video or image folder into the store and frame cache")
    p.add_argument("video", help="video file or folder of images")
    p.add_argument("--fps", type=float, help="frame rate (needed for image folders; default 10)")
    p.add_argument("--trajectory", help="CSV frame,x,y (metres) or frame,lat,lon")
    p.add_argument("--anchors", help="anchor file (scenemark JSON or CSV frame,label)")
    p.set_defaults(func=cmd_ingest)

    p = sub.add_parser("videos", parents=[db], help="list stored videos")
    p.add_argument("--json", action="store_true", help="one JSON array")
    p.set_defaults(func=cmd_videos)

    p = sub.add_parser("anchors", parents=[db], help="export or import anchor sets")
    asub = p.add_subparsers(dest="anchors_command", required=True, metavar="ACTION")
    e = asub.add_parser("export", parents=[db], help="write a video's anchors as JSON or CSV")
    e.add_argument("video", help="video id, path or name")
    e.add_argument("--format", choices=["json", "csv"], default="json")
    e.add_argument("-o", "--output", help="file to write (default: standard output)")
    e.set_defaults(func=cmd_anchors_export)
    i = asub.add_parser("import", parents=[db], help="replace a video's anchors by a file's (all or nothing)")
    i.add_argument("video", help="video id, path or name")
    i.add_argument("file", help="scenemark JSON or CSV frame,label")
    i.add_argument("--author", default="cli")
    i.set_defaults(func=cmd_anchors_import)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``scenemark`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, OSError) as exc:  # user errors: bad input, missing file, unknown video …
        print(f"scenemark: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("scenemark: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
