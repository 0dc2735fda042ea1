"""The Annotators panel: this browser's name, each annotator's own anchor set, and how two sets agree.

A browser's edits carry its name (on a shared server, its login; else the name typed here, kept in
the browser's localStorage, so a reload or a new tab in the same browser comes back with it; a
browser without one is asked once). "Save my anchor set" keeps the video's stored anchors, as they are,
as this annotator's set (``store.save_anchor_set``). Two sets, or a set and the stored anchors, are
compared (``annotator.method.agreement``): Cohen's kappa, boundary F1 within ±0.5 s, and the spans
they disagree on as a list to walk (choosing one seeks to it). "Take B over this span" makes the
stored anchors A's segments with B's over that span: one transaction, one undo step. "Compare
reviewers' verdicts" shows, for the run under review, how each two reviewers' FN/AG verdicts on the
same spans agree.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import viser

from annotator.core.errors import UserError
from annotator.method.agreement import (
    Agreement,
    DisagreementSpan,
    anchor_agreement,
    merge_anchor_sets,
    verdict_agreement,
)

from .session import ClientSession

STORED = "stored anchors"
NAME_KEY = "scenemark.annotator"  # the browser's localStorage key for this page's annotator name
NAME_READ_TIMEOUT_S = 20.0  # a loaded machine answers late; the page works meanwhile
NO_SPAN = "(compare two sets first)"
BOUNDARY_TOLERANCE_S = 0.5


class SetsError(UserError):
    """An annotator name or set choice the page cannot use."""


def span_option(i: int, span: DisagreementSpan) -> str:
    """The disagreement dropdown's text: 'n · start-end · A x / B y'."""
    return f"{i + 1} · {span.start}-{span.end} · A {span.label_a or '-'} / B {span.label_b or '-'}"


def agreement_markdown(agreement: Agreement, a: str, b: str) -> str:
    """The comparison in a few lines."""
    fmt = lambda x: "n/a" if x is None else f"{x:.2f}"  # noqa: E731
    return (f"**{a}** against **{b}**: Cohen's kappa {fmt(agreement.kappa)} over {agreement.frames_compared} frames "
            f"({fmt(agreement.observed)} the same); boundaries within ±{BOUNDARY_TOLERANCE_S:g} s: F1 "
            f"{fmt(agreement.boundary_f1)} (A {agreement.boundaries_a}, B {agreement.boundaries_b}, matched "
            f"{agreement.boundaries_matched}); {len(agreement.spans)} spans disagree.")


@dataclass(frozen=True)
class SetsHandles:
    """The Annotators panel's widgets."""

    who: viser.GuiMarkdownHandle
    name: viser.GuiTextHandle | None  # None on a shared server: the login names the browser
    set_a: viser.GuiDropdownHandle
    set_b: viser.GuiDropdownHandle
    result: viser.GuiMarkdownHandle
    spans: viser.GuiDropdownHandle
    verdicts: viser.GuiMarkdownHandle


@dataclass
class AnchorSetsPanel:
    """One browser's Annotators panel."""

    session: ClientSession
    handles: SetsHandles | None = None
    agreement: Agreement | None = None
    compared: tuple[str, str] | None = None
    _options: tuple[str, ...] = field(default=(STORED,))

    @classmethod
    def attach(cls, session: ClientSession) -> "AnchorSetsPanel":
        """Build the panel on ``session``."""
        panel = cls(session)
        panel.handles = panel._build()
        session.panels["sets"] = panel
        if session.client is not None and session.app.identities is None:
            # The browser's answer needs a round trip: read off the connect path.
            threading.Thread(target=panel.restore_name, name="annotator-name", daemon=True).start()
        return panel

    def restore_name(self) -> None:
        """Use the annotator name this browser kept (in its localStorage); without one, ask once."""
        client = self.session.client
        try:
            stored = client.local_storage.get_item(NAME_KEY, timeout=NAME_READ_TIMEOUT_S)
        except (RuntimeError, TimeoutError):  # gone, or a browser that blocks localStorage
            return
        if stored:
            try:
                self._apply_name(stored, remember=False)
            except SetsError:
                return
            with self.session.writing() as open_:
                if open_ and self.handles.name is not None:
                    self.handles.name.value = self.session.author
        else:
            self.session.notify("Who is annotating?", "Type your name under Annotators: every edit and verdict "
                                "from this browser is recorded with it (kept in this browser).", "blue")

    def _build(self) -> SetsHandles:
        s, gui = self.session, self.session.gui
        shared = s.app.identities is not None
        with gui.add_folder("Annotators", expand_by_default=False):
            who = gui.add_markdown(self._who_text())
            name = None
            if not shared:
                name = gui.add_text("Your name", s.author, hint="the name recorded with this page's edits and sets")
                name.on_update(s.guarded(lambda: self.set_name(name.value)))  # not the page's own write-back
            s.add_button("Save my anchor set", self.save_my_set, hint="keep the stored anchors, as they are now, as your set")
            options = self._set_options()
            set_a = gui.add_dropdown("Set A", options, initial_value=STORED)
            set_b = gui.add_dropdown("Set B", options, initial_value=STORED)
            s.add_button("Compare sets", lambda: self.compare(set_a.value, set_b.value))
            result = gui.add_markdown("")
            spans = gui.add_dropdown("Disagreement", [NO_SPAN])
            spans.on_update(lambda _: s.attempt(lambda: self.go_to_span(spans.value)))
            s.add_button("Take B over this span", lambda: self.take_b(spans.value),
                         hint="the stored anchors become A's segments with B's over the chosen span (one undo step)")
            s.add_button("Compare reviewers' verdicts", self.compare_verdicts,
                         hint="for the run under review: how each two reviewers' FN/AG verdicts agree")
            verdicts = gui.add_markdown("")
        return SetsHandles(who, name, set_a, set_b, result, spans, verdicts)

    def _who_text(self) -> str:
        return f"This page's edits are recorded as **{self.session.author}**."

    def _set_options(self) -> tuple[str, ...]:
        app = self.session.app
        self._options = (STORED, *(f"set: {r.author}" for r in app.store.anchor_sets(app.video.id)))
        return self._options

    def _refresh_options(self) -> None:
        options = self._set_options()
        for dropdown in (self.handles.set_a, self.handles.set_b):
            keep = dropdown.value if dropdown.value in options else STORED
            dropdown.options = options
            dropdown.value = keep

    def set_name(self, name: str) -> None:
        """The name this page's edits are recorded as (not on a shared server: its login names it)."""
        if self.session.app.identities is not None:
            raise SetsError("on a shared server the login names this page's edits")
        self._apply_name(name, remember=True)
        self.session.set_status(f"edits from this page are recorded as {self.session.author}")

    def _apply_name(self, name: str, remember: bool) -> None:
        name = name.strip()
        if not 1 <= len(name) <= 80:
            raise SetsError(f"annotator name {name!r}: expected 1 to 80 characters")
        self.session.author = name
        with self.session.writing() as open_:
            if open_:
                self.handles.who.content = self._who_text()
        if remember and self.session.client is not None:
            self.session.client.local_storage.set_item(NAME_KEY, name)

    def save_my_set(self) -> None:
        """Keep the stored anchors as this annotator's set of the video."""
        app = self.session.app
        saved = app.store.save_anchor_set(app.video.id, self.session.author)
        self._refresh_options()
        self.session.set_status(f"saved {saved.author}'s anchor set: {len(saved.anchors)} anchors")

    def _anchors_of(self, option: str) -> list:
        app = self.session.app
        if option == STORED:
            return list(app.store.anchors(app.video.id))
        if not option.startswith("set: "):
            raise SetsError(f"set {option!r}: expected {STORED!r} or one of the saved sets")
        return list(app.store.anchor_set(app.video.id, option[len("set: "):]).anchors)

    def compare(self, a: str, b: str) -> Agreement:
        """Compare sets ``a`` and ``b`` (dropdown options) and list the spans they disagree on."""
        app = self.session.app
        codes = list(self.session.snapshot.codes)
        tolerance = int(round(BOUNDARY_TOLERANCE_S * app.video.fps))
        self.agreement = anchor_agreement(self._anchors_of(a), self._anchors_of(b), app.video.frame_count, codes, tolerance)
        self.compared = (a, b)
        self.handles.result.content = agreement_markdown(self.agreement, a, b)
        self.handles.spans.options = [span_option(i, s) for i, s in enumerate(self.agreement.spans)] or ["(none)"]
        self.session.set_status(f"{len(self.agreement.spans)} spans where {a} and {b} disagree")
        return self.agreement

    def _span(self, option: str) -> DisagreementSpan | None:
        if self.agreement is None or option in (NO_SPAN, "(none)"):
            return None
        index = int(option.split(" · ", 1)[0]) - 1
        return self.agreement.spans[index]

    def go_to_span(self, option: str) -> None:
        """Seek to the first frame of the chosen disagreement span."""
        span = self._span(option)
        if span is not None:
            self.session.seek(span.start)

    def take_b(self, option: str) -> None:
        """Make the stored anchors A's segments with B's over the chosen span (one undo step)."""
        span = self._span(option)
        if span is None or self.compared is None:
            raise SetsError("compare two sets and choose a span they disagree on first")
        app = self.session.app
        a, b = (self._anchors_of(x) for x in self.compared)
        merged = merge_anchor_sets(a, b, app.video.frame_count, list(self.session.snapshot.codes), [(span.start, span.end)])
        app.store.replace_anchors(app.video.id, merged, None, self.session.author)
        self.session.commit(f"stored anchors: {self.compared[0]} with {self.compared[1]} over frames {span.start}-{span.end}")
        self.compare(*self.compared)

    def compare_verdicts(self) -> str:
        """Each two reviewers' verdicts of the reviewed run on this video: spans both judged, alike,
        Cohen's kappa."""
        run = self.session.review_run
        if run is None:
            raise SetsError("no run under review: pick one under Train")
        app = self.session.app
        by: dict[str, dict] = {}
        for v in app.store.reviewer_verdicts(run.id, app.video.id):
            by.setdefault(v.author, {})[(v.start_frame, v.end_frame)] = v.verdict
        names = sorted(by)
        if len(names) < 2:
            text = f"Run {run.id}: {len(names)} reviewer{'' if len(names) == 1 else 's'} so far; two are needed to compare."
        else:
            lines = [f"Run {run.id}, reviewers' verdicts:"]
            for i, a in enumerate(names):
                for b in names[i + 1:]:
                    agreement = verdict_agreement(by[a], by[b])
                    kappa = "n/a" if agreement.kappa is None else f"{agreement.kappa:.2f}"
                    lines.append(f"- **{a}** / **{b}**: {agreement.both} spans both judged, {agreement.same} alike, "
                                 f"kappa {kappa}")
            text = "\n".join(lines)
        self.handles.verdicts.content = text
        return text
