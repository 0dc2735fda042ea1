"""The Import / export panel: anchor sets out as files, and in with the CLI's validation.

Every download is the bytes ``scenemark anchors export`` writes; an upload is validated exactly as
``scenemark anchors import`` does (format detected) and replaces the video's anchors in one
transaction, or changes nothing and shows every problem.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import viser

from annotator.core.categories import Category
from annotator.formats.common import FILE_SUFFIX, FormatImport
from annotator.formats.detection import export_anchors, parse_format
from annotator.formats.problems import AnchorFileError, FileProblem
from annotator.formats.scenemark import anchor_set_to_json, anchors_to_csv
from server.runs.ingest import import_anchors

from .session import ClientSession

MAX_UPLOAD_BYTES = 5 * 1024 * 1024
# The Other tool dropdown: what the driver reads -> the annotator.formats name.
OTHER_TOOL_FORMATS = {"Label Studio (TimelineLabels JSON)": "labelstudio", "CVAT (tags JSON)": "cvat",
                      "VIA 3 (temporal segments CSV)": "via"}


def parse_uploaded_anchor_file(
    name: str, content: bytes, *, n_frames: int, fps: float, known_categories: Sequence[Category], fingerprint: str | None
) -> FormatImport:
    """Validate an uploaded anchor file exactly as ``scenemark anchors import`` does.

    The same readers and the same format detection (scenemark JSON or CSV, Label Studio, CVAT,
    VIA 3, [frame, label] pairs), with the upload's name as the source; files over MAX_UPLOAD_BYTES are refused with an
    AnchorFileError before they are parsed.
    """
    source = name or "upload"
    if len(content) > MAX_UPLOAD_BYTES:
        message = f"the file is {len(content)} bytes; expected an anchor file of at most {MAX_UPLOAD_BYTES} bytes (5 MB)"
        raise AnchorFileError([FileProblem(source, "", message)])
    return parse_format(
        content, source=source, n_frames=n_frames, fps=fps, known_categories=known_categories, fingerprint=fingerprint
    )


@dataclass(frozen=True)
class TransferHandles:
    """The panel's widgets other than its buttons (those are in ``session.buttons``)."""

    other_tool: viser.GuiDropdownHandle
    upload: viser.GuiUploadButtonHandle


@dataclass
class TransferPanel:
    """One browser's anchor downloads and uploads."""

    session: ClientSession
    handles: TransferHandles | None = None

    @classmethod
    def attach(cls, session: ClientSession) -> "TransferPanel":
        """Build the panel on ``session``."""
        panel = cls(session)
        s, gui = session, session.gui
        with gui.add_folder("Import / export", expand_by_default=False):
            s.add_button("Download JSON", panel.download_json, icon=viser.Icon.DOWNLOAD)
            s.add_button("Download CSV", panel.download_csv, icon=viser.Icon.DOWNLOAD)
            other_tool = gui.add_dropdown("Other tool", tuple(OTHER_TOOL_FORMATS))
            s.add_button("Download for the other tool", panel.download_for_tool, icon=viser.Icon.DOWNLOAD,
                         hint="Label Studio TimelineLabels, CVAT tags or VIA 3 CSV (docs/formats.md)")
            upload = gui.add_upload_button(
                "Upload anchors", icon=viser.Icon.UPLOAD, mime_type="*/*",
                hint="scenemark JSON or CSV, Label Studio, CVAT, VIA 3 or [frame, label] pairs JSON (detected); replaces all anchors",
            )
            upload.on_upload(lambda _: s.attempt(lambda: panel.upload(upload.value.name, upload.value.content)))
        panel.handles = TransferHandles(other_tool, upload)
        session.panels["transfer"] = panel
        return panel

    def _stem(self) -> str:
        return Path(self.session.app.video.name).stem

    def download_json(self) -> None:
        """Send the anchor set as scenemark JSON (the bytes ``scenemark anchors export`` writes)."""
        name = f"{self._stem()}.anchors.json"
        self.session.deliver(name, anchor_set_to_json(self.session.app.anchor_set()).encode("utf-8"))
        self.session.set_status(f"sent {name}")

    def download_csv(self) -> None:
        """Send the anchors as CSV frame,label (the bytes ``scenemark anchors export --format csv`` writes)."""
        app = self.session.app
        name = f"{self._stem()}.anchors.csv"
        self.session.deliver(name, anchors_to_csv(app.store.anchors(app.video.id)).encode("utf-8"))
        self.session.set_status(f"sent {name}")

    def download_for_tool(self) -> None:
        """Send the anchors in the format chosen in Other tool (Label Studio, CVAT or VIA 3)."""
        fmt = OTHER_TOOL_FORMATS[self.handles.other_tool.value]
        name = f"{self._stem()}.anchors{FILE_SUFFIX[fmt]}"
        self.session.deliver(name, export_anchors(self.session.app.anchor_set(), fmt).encode("utf-8"))
        self.session.set_status(f"sent {name}")

    def upload(self, name: str, content: bytes) -> None:
        """Replace the anchors by an uploaded file's, validated as ``scenemark anchors import`` does."""
        app = self.session.app
        read = parse_uploaded_anchor_file(
            name, content, n_frames=app.video.frame_count, fps=app.video.fps,
            known_categories=app.store.categories(), fingerprint=app.video.fingerprint,
        )
        count = import_anchors(app.store, app.video, read.imported, author=self.session.author)
        notes = "".join(f"; {note}" for note in read.notes)
        self.session.commit(f"imported {count} anchors from {name} ({read.format}){notes}")
