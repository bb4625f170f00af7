"""The real UI in Debian's chromium (Playwright): click, see the mask, undo, switch class, save."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import _annot_fixtures as F  # noqa: E402

CHROMIUM = Path("/usr/bin/chromium")
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]

pytestmark = [pytest.mark.browser,
              pytest.mark.skipif(not CHROMIUM.exists(), reason="needs Debian chromium at /usr/bin/chromium")]


def launch(p):
    return p.chromium.launch(executable_path=str(CHROMIUM), args=ARGS)


def test_click_undo_switch_class_save(tmp_path):
    from playwright.sync_api import sync_playwright

    from annotate.engines import OnnxSamEngine
    from annotate.web.server import serve_background
    from annotate.session import Annotation
    from hcdata import format as fmt
    from hcdata.classes import CLASS_ID, PALETTE

    enc, dec = F.export_tiny_sam(tmp_path / "m")
    scan = F.make_toy_scan(tmp_path / "renders", size=128)
    ann = Annotation(scan, OnnxSamEngine(enc, dec))
    srv, _t = serve_background(ann, 0)
    url = f"http://127.0.0.1:{srv.server_address[1]}/"
    x, y = 82.5, 70.5  # on the torso, beside the hand, in full_000
    errors = []
    try:
        with sync_playwright() as p:
            browser = launch(p)
            page = browser.new_page(viewport={"width": 1280, "height": 860})
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(url)
            page.wait_for_function("() => typeof ui !== 'undefined' && ui.state !== null")
            assert "SAM (ONNX)" in page.text_content("#engine")

            def at(ix, iy):  # the canvas zooms and pans: ask the page where an image point is
                return page.evaluate(f"() => ui.toClient({ix}, {iy})")

            def label(ix, iy):
                return page.evaluate(f"() => ui.labels[{int(iy)} * 128 + {int(ix)}]")

            def pixel(ix, iy):  # what the canvas shows at image pixel (ix, iy)
                return page.evaluate(f"() => ui.drawnAt({int(ix) + 0.5}, {int(iy) + 0.5})")

            assert label(x, y) == CLASS_ID["Torso"]  # the body prior
            page.fill("#opacity", "100")
            page.dispatch_event("#opacity", "input")
            page.keyboard.press("d")  # Upper_Clothing, via the shortcut
            assert "Upper_Clothing" in page.text_content("#current")
            page.mouse.click(*at(x, y))
            page.wait_for_function("() => ui.state.points.length === 1")
            assert label(x, y) == CLASS_ID["Upper_Clothing"]
            assert pixel(x - 4, y) == PALETTE[CLASS_ID["Upper_Clothing"]].tolist()  # drawn overlay
            page.keyboard.press("Control+z")
            page.wait_for_function("() => ui.state.points.length === 0")
            assert label(x, y) == CLASS_ID["Torso"]
            page.keyboard.press("2")  # Apparel; sticky across the next clicks
            page.mouse.click(*at(x, y))
            page.wait_for_function("() => ui.state.points.length === 1")
            page.mouse.click(*at(x + 2, y), button="right")  # negative point: a hole
            page.wait_for_function("() => ui.state.points.length === 2")
            # the newer (negative) click's hole takes the older positive point's pixel too
            assert label(x + 2, y) != CLASS_ID["Apparel"] and label(x, y) != CLASS_ID["Apparel"]
            assert label(x - 4, y) == CLASS_ID["Apparel"]
            assert page.locator("#points li").count() == 2
            assert page.is_hidden("#hint")  # the hole changed a fifth of the mask: no hint
            page.mouse.click(*at(x, y + 14), button="right")  # "not Apparel" where none is
            page.wait_for_function("() => ui.state.points.length === 3")
            page.wait_for_function("() => !$('hint').hidden")  # it changed nothing: say so
            assert "brush" in page.text_content("#hint") and "0.00 %" in page.text_content("#hint")
            page.click("#save")
            page.wait_for_function("() => $('status').textContent.startsWith('saved 4 label maps')")
            page.screenshot(path=str(tmp_path / "ui.png"))
            browser.close()
    finally:
        srv.shutdown()
        srv.server_close()
        ann.close()
    assert not errors, errors
    on_disk = fmt.read_png(fmt.label_path(scan, "full_000"))
    assert on_disk[int(y), int(x - 4)] == CLASS_ID["Apparel"]
    # The saved prompts replay headless to the same label maps.
    import json

    fresh = Annotation(F.make_toy_scan(tmp_path / "r2", size=128), OnnxSamEngine(enc, dec),
                       autosave=False, resume=False)
    fresh.load_prompts(json.loads((scan / "annotation" / "prompts.json").read_text()))
    for v in fresh.views:
        np.testing.assert_array_equal(fmt.read_png(fmt.label_path(scan, v)), fresh.labels(v))


def test_zoom_box_unlabelled_review_and_text_only(tmp_path):
    """Wheel zoom keeps the pixel under the cursor and clicks land where drawn; a dragged box
    becomes a box prompt; unlabelled pixels are hatched, Background is not; review mode shows
    where the view disagrees with labels_fused; an error message with HTML stays text."""
    from playwright.sync_api import sync_playwright

    from annotate.engines import OnnxSamEngine
    from annotate.web.server import serve_background
    from annotate.session import Annotation
    from hcdata import format as fmt
    from hcdata.classes import CLASS_ID, IGNORE

    enc, dec = F.export_tiny_sam(tmp_path / "m")
    scan = F.make_toy_scan(tmp_path / "renders", size=128)
    ann = Annotation(scan, OnnxSamEngine(enc, dec))
    lab0 = ann.labels("full_000").copy()
    fused = lab0.copy()
    fused[55:62, 45:55] = CLASS_ID["Hair"]  # on the torso: a region the fusion labels otherwise
    fmt.write_png(scan / "labels_fused" / "full_000.png", fused)
    srv, _t = serve_background(ann, 0)
    url = f"http://127.0.0.1:{srv.server_address[1]}/"
    errors = []
    try:
        with sync_playwright() as p:
            browser = launch(p)
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(url)
            page.wait_for_function("() => typeof ui !== 'undefined' && ui.state !== null")
            page.fill("#opacity", "0")
            page.dispatch_event("#opacity", "input")

            def at(ix, iy):
                return page.evaluate(f"() => ui.toClient({ix}, {iy})")

            def drawn(ix, iy):
                return page.evaluate(f"() => ui.drawnAt({ix}, {iy})")

            rgb = fmt.read_png(fmt.pass_path(scan, "rgb", "full_000"))
            # Unlabelled (the hat, 255) is hatched; Background (0) shows the image untouched.
            hat = np.argwhere((lab0 == IGNORE))
            hatched = [drawn(x + 0.5, y + 0.5) for y, x in hat[:40]]
            assert any(px == [255, 0, 200] for px in hatched)
            assert drawn(3.5, 3.5) == rgb[3, 3].tolist()
            # Zoom 4 steps in on the hand; the image point under the cursor stays put.
            cx, cy = at(64.0, 70.0)
            page.mouse.move(cx, cy)
            s0 = page.evaluate("() => ui.zoom.s")
            for _ in range(4):
                page.mouse.wheel(0, -240)
            page.wait_for_function(f"() => ui.zoom.s > {s0} * 3")
            ax, ay = at(64.0, 70.0)
            assert abs(ax - cx) < 1.5 and abs(ay - cy) < 1.5
            # A click while zoomed lands on the image pixel under the cursor.
            page.keyboard.press("d")  # Upper_Clothing
            page.mouse.click(*at(66.3, 71.8))
            page.wait_for_function("() => ui.state.points.length === 1")
            pt = page.evaluate("() => ui.state.points[0]")
            assert (pt["x"], pt["y"]) == (66.5, 71.5)
            page.keyboard.press("z")  # fit again
            # Box prompt: C, then drag.
            page.keyboard.press("2")  # Apparel
            page.keyboard.press("c")
            page.mouse.move(*at(30.2, 80.2))
            page.mouse.down()
            page.mouse.move(*at(50.0, 95.0))
            page.mouse.move(*at(60.8, 100.8))
            page.mouse.up()
            page.wait_for_function("() => ui.state.points.length >= 2")
            box = page.evaluate("() => ui.state.points.find(p => p.box).box")
            assert np.allclose(box, [30.2, 80.2, 60.8, 100.8], atol=0.3)
            assert page.evaluate("() => ui.labels[90 * 128 + 45]") == CLASS_ID["Apparel"]
            # Review: the planted disagreement is drawn red; the panel says how much.
            page.keyboard.press("l")
            page.wait_for_function("() => ui.reviewData !== null")
            assert "labels_fused" in page.text_content("#review-info")
            assert drawn(50.5, 58.5) == [255, 30, 30]
            assert drawn(100.5, 20.5) != [255, 30, 30]
            # Data never becomes markup: an error message carrying HTML is shown as text.
            page.evaluate("""() => act('POST', `/view/${ui.view}/click`,
                              {x: 1, y: 1, class: '<img src=x onerror="window.pwned=1">'})""")
            page.wait_for_function("() => $('status').classList.contains('err')")
            assert page.evaluate("() => document.querySelectorAll('#status *').length") == 0
            assert page.evaluate("() => window.pwned === undefined")
            page.screenshot(path=str(tmp_path / "review.png"))
            browser.close()
    finally:
        srv.shutdown()
        srv.server_close()
        ann.close()
    assert not errors, errors


def test_queue_search_live_shortcuts_undo_feedback_overview_preview(tmp_path):
    """Two quick clicks both land (queued, not dropped); class search picks a class; shortcuts
    work right after typing a brush size; undo says what it undid and where; the overview counts
    done views; hovering shows a preview mask."""
    from playwright.sync_api import sync_playwright

    from annotate.engines import OnnxSamEngine
    from annotate.web.server import serve_background
    from annotate.session import Annotation
    from hcdata.classes import CLASS_ID

    enc, dec = F.export_tiny_sam(tmp_path / "m")
    scan = F.make_toy_scan(tmp_path / "renders", size=128)
    ann = Annotation(scan, OnnxSamEngine(enc, dec))
    srv, _t = serve_background(ann, 0)
    url = f"http://127.0.0.1:{srv.server_address[1]}/"
    errors = []
    try:
        with sync_playwright() as p:
            browser = launch(p)
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(url)
            page.wait_for_function("() => typeof ui !== 'undefined' && ui.state !== null")

            def at(ix, iy):
                return page.evaluate(f"() => ui.toClient({ix}, {iy})")

            page.uncheck("#lift")
            page.uncheck("#propagate")
            # Class search: "/" focuses it, Enter takes the first match.
            page.keyboard.press("/")
            page.keyboard.type("hair")
            page.keyboard.press("Enter")
            assert page.evaluate("() => ui.cls") == CLASS_ID["Hair"]
            # Typing a brush size does not swallow the next shortcut.
            page.fill("#brush", "9")
            page.keyboard.press("Enter")
            page.keyboard.press("d")
            assert page.evaluate("() => ui.cls") == CLASS_ID["Upper_Clothing"]
            # Two clicks in a row, the second while the first is in flight: both arrive.
            page.mouse.click(*at(60.5, 60.5))
            page.mouse.click(*at(70.5, 80.5))
            page.wait_for_function("() => ui.state.points.length === 2 && ui.pending.length === 0")
            assert len(ann.state["views"]["full_000"]["points"]) == 2
            # Undo names what it undid; the other view's count is untouched.
            page.keyboard.press("Control+z")
            page.wait_for_function("() => $('status').textContent.startsWith('undid click in full_000')")
            assert page.evaluate("() => ui.state.points.length") == 1
            # Overview: n/N done follows Enter.
            assert page.text_content("#overview") == "0/4 done"
            page.keyboard.press("Enter")
            page.wait_for_function("() => $('overview').textContent === '1/4 done'")
            assert page.locator("#strip .thumb.done").count() == 1
            # Hover preview: rest the pointer on the body, a preview layer appears.
            page.mouse.move(*at(50.5, 70.5))
            page.mouse.move(*at(51.5, 70.5))
            page.wait_for_function("() => ui.layers.preview !== null", timeout=10000)
            browser.close()
    finally:
        srv.shutdown()
        srv.server_close()
        ann.close()
    assert not errors, errors
