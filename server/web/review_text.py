"""What the review panels show, as pure functions (no viser, no store): progress and staleness text,
run and mismatch options, span navigation, the prediction strip under the reference strip (same
column geometry as ``timeline.py``), Table I, confusion and S̃ as markdown, the DS plot data.
Unit-tested on tiny inputs."""
from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np

from annotator.core.categories import NO_LABEL_RGB, hex_to_rgb
from annotator.method.evaluation import TableOne
from annotator.method.sampling import MIN_ANCHORS
from store import Run

from ..runs.jobs import JobProgress
from .timeline import DEFAULT_HEIGHT, View, check_view, column_frames, frame_column

if TYPE_CHECKING:
    pass

log = logging.getLogger(__name__)

NO_RUN_OPTION = "(no model yet)"
PICK_RUN_OPTION = "(choose a run)"
NO_SPAN_OPTION = "(no mismatches)"
NO_MODEL_TEXT = f"No model yet: mark at least {MIN_ANCHORS} anchors, then press **Train**."
# The Predictions as dropdown: what the driver reads -> the annotator.formats name.
PREDICTION_EXPORTS = {"CSV, one row a frame (with scores)": "csv", "Label Studio (TimelineLabels JSON)": "labelstudio",
                      "CVAT (tags JSON)": "cvat", "VIA 3 (temporal segments CSV)": "via"}
VERDICT_BAND_ROWS = 6  # bottom rows of the prediction strip mark mismatch spans
UNREVIEWED_RGB = (110, 110, 110)
AG_RGB = (255, 255, 255)
FN_RGB = (0, 0, 0)
# ----------------------------------------------------------------------------- pure helpers


def format_eta(seconds: float | None) -> str:
    """ETA as 'm:ss' ('?' when unknown): 65.2 -> '1:05'."""
    if seconds is None or not math.isfinite(seconds):
        return "?"
    whole = max(0, int(round(seconds)))
    return f"{whole // 60}:{whole % 60:02d}"


def progress_text(p: JobProgress) -> str:
    """One line for a job: stage, step/total, loss and ETA while training; frames while embedding;
    a percentage while a transfer run's features are computed (or waited for)."""
    what = f"run {p.run_id}" if p.kind == "train" else f"labelling video {p.video_id} with run {p.run_id}"
    if p.status == "queued":
        return f"{what}: queued (its worker is starting)"
    if p.status == "running":
        stage = p.stage or "starting"
        if stage == "training" and p.total:
            loss = "?" if p.loss is None else f"{p.loss:.4f}"
            return f"{what} · training · step {p.step}/{p.total} · loss {loss} · ETA {format_eta(p.eta_s)}"
        if p.frames_total and stage.startswith("features"):
            # the backbone's frames, then the odometry's: a count of neither is the video's frames
            return f"{what} · {stage} · {progress_percent(p):.0f} %"
        if p.frames_total:
            return f"{what} · {stage} · {p.frames_done}/{p.frames_total} frames"
        return f"{what} · {stage}"
    if p.status == "done":
        return f"{what}: done"
    if p.error:
        return f"{what}: {p.status}: {p.error}"
    return f"{what}: {p.status}"


def progress_percent(p: JobProgress) -> float:
    """The progress bar's value 0..100: training steps while training, frames while embedding."""
    if p.status == "done":
        return 100.0
    if p.stage not in (None, "training") and p.frames_total:
        return 100.0 * min(1.0, p.frames_done / p.frames_total)
    return 100.0 * p.fraction


def stale_text(edits: int, run_id: int) -> str:
    """'' when the run saw the current anchors, else 'Model is stale: N anchor edits since run R'."""
    if edits <= 0:
        return ""
    return f"**Model is stale:** {edits} anchor edit{'s' if edits != 1 else ''} since run {run_id}"


def run_option(run: Run, labelled_here: bool, trained_on: str) -> str:
    """The Run dropdown's text: 'run 7 · fast · trained on drive.mp4 · 03:41' (+ ' · not labelled here')."""
    finished = (run.finished_at or run.created_at or "")[11:16]
    text = f"run {run.id} · {run.preset} · trained on {trained_on}" + (f" · {finished}" if finished else "")
    return text if labelled_here else text + " · not labelled here"


def video_option(video) -> str:
    """The Video dropdown's text: '2 · drive.mp4 · 5400 frames'."""
    return f"{video.id} · {video.name} · {video.frame_count} frames"


def option_run_id(option: str) -> int | None:
    """The run id a Run dropdown option names (None for the no-model placeholder)."""
    head = option.split(" · ", 1)[0]
    return int(head[4:]) if head.startswith("run ") and head[4:].isdigit() else None


def span_option(index: int, count: int, span: tuple[int, int], verdict: str | None) -> str:
    """The mismatch dropdown's text: '3/41 · 120–140 · FN' (or 'unreviewed')."""
    return f"{index + 1}/{count} · {span[0]}–{span[1]} · {verdict or 'unreviewed'}"


def option_span_index(option: str) -> int | None:
    """The 0-based span index a mismatch option names (None for the placeholder)."""
    head = option.split("/", 1)[0]
    return int(head) - 1 if head.isdigit() else None


def next_span(spans: Sequence[tuple[int, int]], frame: int) -> int | None:
    """Index of the first span starting after ``frame`` (None when there is none)."""
    return next((i for i, (s, _) in enumerate(spans) if s > frame), None)


def previous_span(spans: Sequence[tuple[int, int]], frame: int) -> int | None:
    """Index of the last span ending before ``frame``, or else the last starting before it (None: none)."""
    before = [i for i, (s, _) in enumerate(spans) if s < frame]
    if not before:
        return None
    i = before[-1]
    # Inside span i (frame in (start, end]): "previous" is the span before it, as in a player.
    return i - 1 if spans[i][1] >= frame and i > 0 else i


def span_at(spans: Sequence[tuple[int, int]], frame: int) -> int | None:
    """Index of the span containing ``frame`` (None outside every span)."""
    starts = np.asarray([s for s, _ in spans], np.int64)
    i = int(np.searchsorted(starts, frame, side="right")) - 1
    return i if i >= 0 and spans[i][0] <= frame <= spans[i][1] else None


def prediction_strip(
    pred: np.ndarray,
    codes: Sequence[str],
    colors: Mapping[str, str],
    spans: Sequence[tuple[int, int]],
    verdicts: Mapping[tuple[int, int], str],
    width: int,
    height: int = DEFAULT_HEIGHT,
    view: View | None = None,
) -> np.ndarray:
    """The predicted-label strip, uint8 RGB (height, width, 3), with the reference strip's geometry
    over the frames of ``view`` (None: the whole video).

    Column ``c`` shows the prediction of frame ``column_frames(n, width, view)[c]``; the bottom
    VERDICT_BAND_ROWS rows mark each mismatch span (its part inside the view) from
    ``frame_column(start)`` to ``frame_column(end)``: grey unreviewed, white AG, black FN.
    """
    n = len(pred)
    first, last = check_view(view, n)
    palette = np.asarray([hex_to_rgb(colors[c]) if c in colors else NO_LABEL_RGB for c in codes], np.uint8)
    strip = np.empty((height, width, 3), np.uint8)
    strip[:] = palette[np.asarray(pred, np.int64)[column_frames(n, width, (first, last))]]
    band = {None: UNREVIEWED_RGB, "AG": AG_RGB, "FN": FN_RGB}
    for span in spans:
        start, end = max(span[0], first), min(span[1], last)
        if start > end:
            continue
        left, right = frame_column(start, n, width, (first, last)), frame_column(end, n, width, (first, last))
        strip[height - VERDICT_BAND_ROWS :, left : right + 1] = band[verdicts.get(span)]
    return strip


def table_one_markdown(t: TableOne) -> str:
    """The paper's Table I for one video: frames and % of TP, AG, FN, unreviewed, and TP + AG."""

    def pct(x: float) -> str:
        return "–" if not math.isfinite(x) else f"{x:.1f} %"

    rows = [
        ("TP (prediction = reference)", t.tp, t.tp_pct),
        ("AG (arguable)", t.ag, t.ag_pct),
        ("FN (wrong)", t.fn, t.fn_pct),
        ("unreviewed mismatch", t.unreviewed, t.unreviewed_pct),
    ]
    lines = ["| Table I | frames | share |", "|---|---|---|"]
    lines += [f"| {name} | {count} | {pct(share)} |" for name, count, share in rows]
    lines.append(f"| **TP + AG** | {t.tp + t.ag} | {pct(t.positive_pct)} |")
    lines.append(f"\nOver {t.n_reference} frames with a reference label.")
    return "\n".join(lines)


def matrix_markdown(title: str, matrix: Sequence[Sequence[Any]], codes: Sequence[str], digits: int | None = None) -> str:
    """A square matrix as a markdown table with ``codes`` on both axes (None/NaN shown as '–')."""

    def cell(x: Any) -> str:
        if x is None or (isinstance(x, float) and not math.isfinite(x)):
            return "–"
        return f"{x:.{digits}f}" if digits is not None else str(x)

    lines = [f"| {title} | " + " | ".join(codes) + " |", "|---|" + "---|" * len(codes)]
    lines += [f"| **{code}** | " + " | ".join(cell(x) for x in row) + " |" for code, row in zip(codes, matrix)]
    return "\n".join(lines)


def scores_markdown(scores: dict, s_tilde: np.ndarray) -> str:
    """Strict accuracy, the confusion matrix (rows reference) and S̃ between categories."""
    codes = scores["categories"]
    accuracy = scores["strict_accuracy"]
    head = f"**Strict accuracy:** {'–' if accuracy is None else f'{100 * accuracy:.1f} %'}"
    confusion = matrix_markdown("ref \\ pred", scores["confusion"]["matrix"], codes)
    similarity = matrix_markdown("S̃", [[float(x) for x in row] for row in s_tilde], codes, digits=3)
    return f"{head}\n\n**Confusion** (frames; rows reference, columns predicted)\n\n{confusion}\n\n**S̃** (mean z·z between categories)\n\n{similarity}"


def ds_plot_data(ds: np.ndarray, profiles: np.ndarray) -> tuple[np.ndarray, ...]:
    """uplot data for the DS plot: bin centres in [-1, 1], the frame's DS, then each category's SCP."""
    bins = ds.shape[-1]
    centres = -1.0 + (np.arange(bins, dtype=np.float64) + 0.5) * (2.0 / bins)
    return (centres, np.asarray(ds, np.float64).reshape(bins), *(np.asarray(p, np.float64) for p in profiles))


def score_heading(rule: str, smooth_seconds: float) -> tuple[str, str]:
    """Column headings of the current frame's scores under a run's labelling rule."""
    what = {"ds_scp": ("SCP", "JS-D"), "calibrated": ("category", "1 - probability")}.get(rule, ("centroid", "distance"))
    return what if smooth_seconds <= 0 else (what[0], f"{what[1]}, mean over {smooth_seconds:g} s")


def frame_markdown(frame: int, codes: Sequence[str], names: Mapping[str, str], pred: int, ref: int,
                   divergences: np.ndarray, heading: tuple[str, str] = ("SCP", "JS-D"),
                   confidence: float | None = None) -> str:
    """The current frame's predicted and reference label, how sure the run is of it (when the run
    has a calibration) and its score for each category (JS-D to each SCP, or distance to each
    class centroid; lowest wins)."""
    ref_text = "none (before the first anchor)" if ref < 0 else f"{codes[ref]} {names.get(codes[ref], '')}"
    sure = "" if confidence is None else f" ({100 * confidence:.0f} % sure)"
    lines = [
        f"**Frame {frame}:** predicted **{codes[pred]}** {names.get(codes[pred], '')}{sure} · reference {ref_text}",
        "",
        f"| {heading[0]} | {heading[1]} |",
        "|---|---|",
    ]
    lines += [
        f"| {'**' + code + '**' if j == pred else code} | {divergences[j]:.4f} |" for j, code in enumerate(codes[: len(divergences)])
    ]
    return "\n".join(lines)


