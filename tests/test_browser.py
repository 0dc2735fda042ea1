"""The annotator in a real browser: headless Debian chromium driven by Playwright.

Open the page, scrub, drop three anchors (two by keys, one by a button), undo one, reload and see
the same anchors, download the JSON and check it, upload a bad file and see the CLI's error with
nothing changed. A screenshot is saved to ``test-artifacts/annotator.png``.

Review: on a run stored with known labels (tests.test_review.fake_run; training itself is covered
by tests/test_review.py), go to the first mismatch by key, tag it FN, the next AG, and read the
updated Table I in the page; a screenshot of the review view goes to ``test-artifacts/review.png``.
Then the review tools: the doubt queue by key, a suggested anchor accepted and undone, a nudge, the
zoomed strip and a click on its slider, the embedding map and a click on a point
(``suggestions.png``, ``zoomed.png``, ``embedding-map.png``).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from annotator.core.anchors import Anchor
from server.runs.ingest import ingest
from server.runs.paths import DataDir
from server.web.app import AnnotatorApp
from server.web.session import READY_TEXT
from store import open_store
from tests.browser import chromium_page, wait_for_clients
from tests.test_review import ANCHORS, fake_run
from tests.test_video import write_barcode_video
from tests.waiting import wait_for

pytestmark = pytest.mark.browser

N = 90  # frames, 30 fps
ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"
VIEWPORT = (1500, 950)


@pytest.fixture
def served(tmp_path):
    clip = write_barcode_video(tmp_path / "clip.mp4", N)
    data = DataDir(tmp_path / "data" / "scenemark.db")
    store = open_store(data.db)
    result = ingest(store, data, clip)
    app = AnnotatorApp.start(store, data, result.video, result.cache, port=0)
    yield app, store, result.video
    app.close()
    store.close()


def eventually(check, timeout: float = 10.0, what: str = "condition"):
    """Poll ``check`` until it returns a truthy value (the page and the server are asynchronous)."""
    return wait_for(check, timeout, what, poll_s=0.05)


def open_page(page, app) -> None:
    page.goto(app.url)
    page.get_by_text(READY_TEXT).first.wait_for(timeout=30_000)
    wait_for_clients(app.server)


def focus_canvas(page) -> None:
    # Hotkeys need the focus outside text fields; the page's own html element takes the click.
    page.mouse.click(VIEWPORT[0] * 0.6, VIEWPORT[1] * 0.63)


def slider_value(page) -> int:
    return int(page.get_by_role("slider").first.get_attribute("aria-valuenow"))


def test_annotate_reload_export_and_reject_a_bad_upload(served, tmp_path):
    app, store, video = served
    with chromium_page(VIEWPORT) as page:
        open_page(page, app)
        first_image = page.locator("img[src^='blob:']").first.get_attribute("src")

        # Scrub: keyboard on the slider moves it and the picture follows.
        slider = page.get_by_role("slider").first
        slider.focus()
        for _ in range(5):
            page.keyboard.press("ArrowRight")
        eventually(lambda: slider_value(page) == 5, what="slider at frame 5")
        eventually(lambda: page.locator("img[src^='blob:']").first.get_attribute("src") != first_image,
                   what="a new frame image")

        # Anchor 1 by key at frame 5: digit 1 = SR.
        focus_canvas(page)
        page.keyboard.press("1")
        eventually(lambda: [(a.frame, a.label) for a in store.anchors(video.id)] == [(5, "SR")], what="SR at 5")

        # Step +10 twice with L's big brother (U/O = ±10), then drop TR by key 2 at frame 25.
        page.keyboard.press("o")
        page.keyboard.press("o")
        eventually(lambda: slider_value(page) == 25, what="slider at frame 25")
        page.keyboard.press("2")
        eventually(lambda: len(store.anchors(video.id)) == 2, what="second anchor")

        # Anchor 3 by button: seek with the button group to frame 35, then the "AT" button.
        page.get_by_role("button", name="+10", exact=True).click()
        eventually(lambda: slider_value(page) == 35, what="slider at frame 35")
        page.get_by_role("button", name="AT", exact=True).click()
        expected = [Anchor(5, "SR"), Anchor(25, "TR"), Anchor(35, "AT")]
        eventually(lambda: store.anchors(video.id) == expected, what="three anchors")

        # Undo the last one by key.
        focus_canvas(page)
        page.keyboard.press("z")
        eventually(lambda: store.anchors(video.id) == expected[:2], what="undo of the AT anchor")
        eventually(lambda: page.get_by_text("Undo: 2 · Redo: 1").count() > 0, what="undo counts in the page")

        # Reload: the page shows the stored anchors again (the anchor list names them).
        page.reload()
        page.get_by_text(READY_TEXT).first.wait_for(timeout=30_000)
        eventually(lambda: page.get_by_text(re.compile(r"\bTR\b")).count() > 0, what="anchors after reload")
        table = page.locator("table").filter(has_text="TR").first.inner_text()
        assert "SR" in table and "TR" in table and "AT" not in table

        # Export JSON: the downloaded file is the stored anchor set.
        page.get_by_text("Import / export", exact=True).click()
        with page.expect_download() as download_info:
            page.get_by_role("button", name="Download JSON").click()
        downloaded = tmp_path / "export.json"
        download_info.value.save_as(downloaded)
        doc = json.loads(downloaded.read_text())
        assert doc["format"] == "scenemark.anchors" and doc["video"]["frames"] == N
        assert doc["anchors"] == [{"frame": 5, "label": "SR"}, {"frame": 25, "label": "TR"}]

        # A bad upload shows the reader's error and changes nothing.
        bad = tmp_path / "bad.csv"
        bad.write_text("frame,label\n3,SR\n500,XX\n")
        before = store.anchor_revision(video.id)
        page.locator("input[type=file]").first.set_input_files(str(bad))
        error = page.get_by_text(re.compile(r"bad\.csv.*line 3")).first
        error.wait_for(timeout=10_000)
        assert store.anchors(video.id) == expected[:2]
        assert store.anchor_revision(video.id) == before

        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "annotator.png"))


def table_row(page, name: str) -> str:
    """The text of the Table I row whose first cell is ``name``, as the page renders it."""
    cell = page.locator("td", has_text=re.compile(rf"^{re.escape(name)}$"))  # not the Keyboard help's rows
    return page.locator("tr", has=cell).first.inner_text()


def test_review_tags_mismatches_by_key_and_the_table_follows(tmp_path):
    clip = write_barcode_video(tmp_path / "clip.mp4", 60)
    data = DataDir(tmp_path / "data" / "scenemark.db")
    store = open_store(data.db)
    video = ingest(store, data, clip).video
    store.replace_anchors(video.id, ANCHORS, None, "driver")
    run, _ = fake_run(store, data, video)  # mismatches at 5-7, 30-31 and 50-59 of 60 frames
    app = AnnotatorApp.start(store, data, video, app_cache(data, video), port=0)
    try:
        with chromium_page(VIEWPORT) as page:
            open_page(page, app)
            eventually(lambda: "unreviewed mismatch" in table_row(page, "unreviewed mismatch"), what="Table I")
            assert re.search(r"15\s+25\.0 %", table_row(page, "unreviewed mismatch"))
            focus_canvas(page)
            page.keyboard.press("m")
            eventually(lambda: slider_value(page) == 5, what="the first mismatch")
            page.keyboard.press("f")
            eventually(lambda: [(v.start_frame, v.verdict) for v in store.verdicts(run.id)] == [(5, "FN")], what="FN stored")
            page.keyboard.press("m")
            eventually(lambda: slider_value(page) == 30, what="the second mismatch")
            page.keyboard.press("g")
            eventually(lambda: len(store.verdicts(run.id)) == 2, what="AG stored")
            eventually(lambda: re.search(r"3\s+5\.0 %", table_row(page, "FN (wrong)")), what="FN in the page's table")
            eventually(lambda: re.search(r"2\s+3\.3 %", table_row(page, "AG (arguable)")), what="AG in the page's table")
            assert re.search(r"10\s+16\.7 %", table_row(page, "unreviewed mismatch"))
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "review.png"))
    finally:
        app.close()
        store.close()


def app_cache(data: DataDir, video):
    from server.runs.pipeline import video_cache

    return video_cache(data, video)


def test_token_login_then_edits_carry_the_logged_in_name(tmp_path):
    """``serve --share`` in a real browser: 401 without the token, the token URL logs in (the token
    leaves the address bar for an HttpOnly cookie), keys edit under the login's name, a reload stays
    logged in, and an upload of several MB goes through the proxy to the annotator's own check."""
    from tests.sharing import shared_server

    with shared_server(tmp_path, frames=N, users=("ana",)) as s, chromium_page(VIEWPORT) as page:
        response = page.goto(f"{s.proxy_http}/")
        assert response.status == 401 and "not logged in" in page.content()
        page.goto(f"{s.proxy_http}/?token={s.tokens['ana']}")
        page.get_by_text(READY_TEXT).first.wait_for(timeout=30_000)
        wait_for_clients(s.app.server)
        assert "token" not in page.url
        [cookie] = page.context.cookies()
        assert (cookie["name"], cookie["value"], cookie["httpOnly"], cookie["sameSite"], cookie["secure"]) == (
            "scenemark_token", s.tokens["ana"], True, "Strict", False)
        assert "scenemark_token" not in page.evaluate("document.cookie")  # out of the page's scripts' reach

        slider = page.get_by_role("slider").first
        slider.focus()
        for _ in range(3):
            page.keyboard.press("ArrowRight")
        eventually(lambda: slider_value(page) == 3, what="slider at frame 3")
        focus_canvas(page)
        page.keyboard.press("2")
        eventually(lambda: [(r.frame, r.label, r.author) for r in s.store.anchor_records(s.video.id)] == [(3, "TR", "ana")],
                   what="TR at 3 by ana")

        page.reload()
        page.get_by_text(READY_TEXT).first.wait_for(timeout=30_000)
        eventually(lambda: page.get_by_text("Undo: 1 · Redo: 0").count() > 0, what="the stored edit after reload")

        big = tmp_path / "big.csv"
        big.write_text("frame,label\n" + "3,XX\n" * 600_000)  # 3 MB: several websocket messages' worth
        page.get_by_text("Import / export", exact=True).click()
        page.locator("input[type=file]").first.set_input_files(str(big))
        # The annotator's own check answers (viser's client sends the file in parts, each forwarded).
        page.get_by_text(re.compile(r"big\.csv.*line 2")).first.wait_for(timeout=30_000)
        assert [(r.frame, r.label, r.author) for r in s.store.anchor_records(s.video.id)] == [(3, "TR", "ana")]
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "shared.png"))


def test_queue_suggestion_nudge_zoom_and_embedding_map_by_key_and_click(tmp_path, monkeypatch):
    """The annotator's name kept by the browser over a reload, then the review tools of issue 16 in a
    real browser: walk the doubt queue by key, accept a
    suggested anchor and undo it, nudge an anchor, zoom the strip and click the slider to seek,
    show the embedding map and click a point; a screenshot of each view."""
    from server.web import trajectory_view

    monkeypatch.setattr("server.web.review_data.SUGGEST_MIN_SECONDS", 0.5)  # a 2 s clip: segments under 3 s
    clip = write_barcode_video(tmp_path / "clip.mp4", 60)
    data = DataDir(tmp_path / "data" / "scenemark.db")
    store = open_store(data.db)
    video = ingest(store, data, clip).video
    store.replace_anchors(video.id, [Anchor(0, "SR"), Anchor(20, "TR"), Anchor(58, "AT")], None, "driver")
    # The run sees AT from 40: a mismatch span 40-57 (the queue's first) and a suggested anchor at 40.
    run, _ = fake_run(store, data, video, labels=["SR"] * 20 + ["TR"] * 20 + ["AT"] * 20)
    app = AnnotatorApp.start(store, data, video, app_cache(data, video), port=0)
    ARTIFACTS.mkdir(exist_ok=True)
    try:
        with chromium_page(VIEWPORT) as page:
            open_page(page, app)
            # The annotator's name, typed once, is kept by the browser: a reload comes back with it.
            page.get_by_text("Annotators", exact=True).click()
            # viser's label is not tied to its input: the innermost row holding both.
            row = page.locator("div").filter(has=page.get_by_text("Your name", exact=True)).filter(has=page.locator("input"))
            name = row.last.locator("input").first
            name.fill("ana")
            name.press("Enter")
            eventually(lambda: next(iter(app.sessions.values())).author == "ana", what="the name typed", timeout=20.0)
            page.reload()
            page.get_by_text(READY_TEXT).first.wait_for(timeout=30_000)
            eventually(lambda: len(app.sessions) == 1 and next(iter(app.sessions.values())).author == "ana",
                       what="the name back after a reload", timeout=30.0)
            [session] = app.sessions.values()
            eventually(lambda: session.panels["review"].suggestions, what="the suggestions", timeout=20.0)
            page.screenshot(path=str(ARTIFACTS / "suggestions.png"))
            page.keyboard.press("v")  # no click first: a freshly loaded page takes keys
            eventually(lambda: slider_value(page) == 40, what="the doubt queue's first span", timeout=20.0)
            page.keyboard.press("Shift+Y")  # the suggestion here: an AT anchor at 40
            eventually(lambda: [a.frame for a in store.anchors(video.id)] == [0, 20, 40, 58], what="the accepted anchor", timeout=20.0)
            assert store.history(video.id)[-1].author == "ana"
            page.keyboard.press("z")
            eventually(lambda: [a.frame for a in store.anchors(video.id)] == [0, 20, 58], what="its undo", timeout=20.0)
            page.keyboard.press("t")  # nudge the anchor at or before 40 (TR at 20) a frame later
            eventually(lambda: [a.frame for a in store.anchors(video.id)] == [0, 21, 58], what="the nudge", timeout=20.0)
            eventually(lambda: slider_value(page) == 21, what="the cursor on the nudged anchor", timeout=20.0)

            page.keyboard.press("i")  # zoom in: 30 of the 60 frames around 21
            first, last = eventually(lambda: session.view if session.view != (0, 59) else None, what="a zoomed view", timeout=20.0)
            slider = page.get_by_role("slider").first
            eventually(lambda: slider.get_attribute("aria-valuemax") == str(last), what="the slider spans the view", timeout=20.0)
            track = page.locator(".mantine-Slider-track").first.bounding_box()
            page.mouse.click(track["x"] + 0.75 * track["width"], track["y"] + track["height"] / 2)
            target = first + round(0.75 * (last - first))
            eventually(lambda: abs(slider_value(page) - target) <= 1, what=f"a click on the slider at frame {target}", timeout=20.0)
            eventually(lambda: abs(session.frame - target) <= 1, what="the page at the clicked frame", timeout=20.0)
            page.screenshot(path=str(ARTIFACTS / "zoomed.png"))

            page.get_by_role("combobox", name="Show").click()
            page.get_by_role("option", name=trajectory_view.VIEWS[1]).click()
            view = session.panels["trajectory"]
            eventually(lambda: view.source == "embedding map", what="the embedding map", timeout=20.0)
            aim = 7
            camera = session.client.camera
            fitted = trajectory_view.top_down_fit(view.geometry.size, camera.fov, (camera.image_width, camera.image_height),
                                                  trajectory_view.CONTROL_PANEL_PX)
            # The browser moves its camera there (and says so): project with what it reports.
            eventually(lambda: abs(float(camera.position[2]) - fitted[1]) < 1e-3 * fitted[1], what="the camera on the map", timeout=20.0)
            # One click can go unanswered in a loaded CI run (seen once in a full run, never alone):
            # software WebGL redraws the scene in 100-150 ms, and the camera may still be settling.
            # So click again, projected anew, until the page seeks; where it lands is checked below.
            for _ in range(5):
                x, y = project_top_down(camera, view.geometry.scene_xy(aim))
                canvas = page.locator("canvas").first.bounding_box()
                page.mouse.click(canvas["x"] + x, canvas["y"] + y)
                try:
                    eventually(lambda: session.frame != target, what="a seek from the map", timeout=5.0)
                    break
                except AssertionError:
                    continue
            assert session.frame != target, "five clicks on the embedding map and no seek"
            radius = trajectory_view.PICK_RADIUS_FRACTION * view.geometry.extent
            picked = view.geometry.scene_xy(session.frame)
            assert float(np.hypot(*(picked - view.geometry.scene_xy(aim)))) <= radius
            eventually(lambda: slider_value(page) == session.frame, what="the slider at the picked frame", timeout=20.0)
            page.screenshot(path=str(ARTIFACTS / "embedding-map.png"))
    finally:
        app.close()
        store.close()


def project_top_down(camera, xy) -> tuple[float, float]:
    """Canvas pixel of scene point ``xy`` (z = 0) under the page's top-down camera (square pixels)."""
    import math

    height = float(camera.position[2])
    per_px = 2 * height * math.tan(float(camera.fov) / 2) / float(camera.image_height)
    look = camera.look_at
    return (camera.image_width / 2 + (float(xy[0]) - float(look[0])) / per_px,
            camera.image_height / 2 - (float(xy[1]) - float(look[1])) / per_px)
