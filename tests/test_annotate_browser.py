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

    from annotate.engine import OnnxSamEngine
    from annotate.server import serve_background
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
            assert label(x, y) != CLASS_ID["Apparel"] and label(x - 4, y) == CLASS_ID["Apparel"]
            assert page.locator("#points li").count() == 2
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
