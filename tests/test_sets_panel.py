"""The Annotators panel in the page without a browser: this page's name, saving an annotator's
set, comparing two sets and taking B's labels over a span they disagree on (one undo step)."""

from __future__ import annotations

import pytest

from annotator.core.anchors import Anchor
from server.runs.ingest import ingest
from server.runs.paths import DataDir
from server.web import sets_panel as sp
from store import open_store
from tests.test_review import open_page, start_app
from tests.test_video import write_barcode_video


@pytest.fixture
def app(tmp_path):
    data = DataDir(tmp_path / "data" / "scenemark.db")
    store = open_store(data.db)
    video = ingest(store, data, write_barcode_video(tmp_path / "clip.mp4", 60)).video  # 30 fps: ±0.5 s is 15 frames
    store.replace_anchors(video.id, [Anchor(0, "SR"), Anchor(20, "TR"), Anchor(40, "SR")], None, "ana")
    app = start_app(store, data, video)
    try:
        yield app
    finally:
        app.close()
        store.close()


def test_two_annotators_sets_are_compared_and_merged_in_the_page(app) -> None:
    store, video = app.store, app.video
    page = open_page(app)
    panel = page.panels["sets"]
    panel.handles.name.value = "ana"
    assert page.author == "ana" and "recorded as **ana**" in panel.handles.who.content
    page.buttons["Save my anchor set"].value = True
    assert page.status == "saved ana's anchor set: 3 anchors"
    store.save_anchor_set(video.id, "bo", [Anchor(0, "SR"), Anchor(24, "TR"), Anchor(45, "AT")])
    page.buttons["Save my anchor set"].value = True  # refreshes the choices too
    assert panel.handles.set_a.options == (sp.STORED, "set: ana", "set: bo")
    panel.handles.set_a.value, panel.handles.set_b.value = "set: ana", "set: bo"
    page.buttons["Compare sets"].value = True
    spans = panel.agreement.spans
    assert [(s.start, s.end, s.label_a, s.label_b) for s in spans] == [(20, 23, "TR", "SR"), (40, 44, "SR", "TR"),
                                                                       (45, 59, "SR", "AT")]
    assert "Cohen's kappa" in panel.handles.result.content and "3 spans disagree" in panel.handles.result.content
    panel.handles.spans.value = panel.handles.spans.options[2]
    assert page.wait_listeners() and page.frame == 45  # choosing a span seeks to it
    page.buttons["Take B over this span"].value = True
    assert store.anchors(video.id) == [Anchor(0, "SR"), Anchor(20, "TR"), Anchor(40, "SR"), Anchor(45, "AT")]
    assert store.history(video.id)[-1].author == "ana"
    store.undo(video.id)  # the merge was one step
    assert store.anchors(video.id) == [Anchor(0, "SR"), Anchor(20, "TR"), Anchor(40, "SR")]


def test_a_name_out_of_range_and_a_merge_before_a_comparison_are_refused(app) -> None:
    page = open_page(app)
    panel = page.panels["sets"]
    before = page.author
    panel.handles.name.value = "  "
    assert page.status == "annotator name '': expected 1 to 80 characters" and page.author == before
    page.buttons["Take B over this span"].value = True
    assert page.status == "compare two sets and choose a span they disagree on first"


def test_two_reviewers_verdicts_are_compared_for_the_run_under_review(app) -> None:
    store, video = app.store, app.video
    page = open_page(app)
    panel = page.panels["sets"]
    page.buttons["Compare reviewers' verdicts"].value = True
    assert page.status == "no run under review: pick one under Train"
    run = store.create_run(video.id, "fast", {})
    page.set_review_run(store.get_run(run.id))
    store.set_verdict(run.id, video.id, 20, 23, "FN", "", "ana")
    store.set_verdict(run.id, video.id, 20, 23, "FN", "", "bo")
    store.set_verdict(run.id, video.id, 40, 44, "AG", "", "bo")
    text = panel.compare_verdicts()
    assert text == f"Run {run.id}, reviewers' verdicts:\n- **ana** / **bo**: 1 spans both judged, 1 alike, kappa 1.00"
