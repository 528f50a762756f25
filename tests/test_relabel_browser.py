"""End to end in a real headless Chromium: open a scan in the label editor, drag a rectangle over a
wrongly labelled floor patch, save, and check the label files on disk and the re-mapped point labels.

Needs the Playwright Python package and Debian's chromium (/usr/bin/chromium; Playwright cannot download
its own browser here). Set BINSEG_SCREENSHOT_DIR to keep the screenshots (docs/img/editor_*.png).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from binseg.autolabel.files import label_map_path, read_label_map
from binseg.io.layout import read_scan, scan_dir
from binseg.types import BACKGROUND, WORKPIECE
from test_relabel_app import FALSE_PATCH, PLATE, _inside, make_dataset, patch_cells

CHROMIUM = Path(os.environ.get("BINSEG_CHROMIUM", "/usr/bin/chromium"))
LAUNCH_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
               "--disable-background-networking", "--disable-component-update", "--disable-sync"]

pytestmark = pytest.mark.browser


@pytest.fixture
def browser():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("browser test needs Playwright: pip install playwright (the browser itself: apt install chromium)")
    if not CHROMIUM.is_file():
        pytest.skip(f"browser test needs Chromium at {CHROMIUM}: apt install chromium (or set BINSEG_CHROMIUM)")
    with sync_playwright() as playwright:
        instance = playwright.chromium.launch(executable_path=str(CHROMIUM), args=LAUNCH_ARGS, headless=True)
        try:
            yield instance
        finally:
            instance.close()


def _screenshot(page, tmp_path, name):
    path = tmp_path / f"editor_{name}.png"
    page.screenshot(path=str(path))
    keep = os.environ.get("BINSEG_SCREENSHOT_DIR")
    if keep:
        Path(keep).mkdir(parents=True, exist_ok=True)
        shutil.copy(path, Path(keep) / path.name)
    return path


def _client_xy(page, grid, row, col):
    """Screen position of the centre of a cell: the canvas draws row 0 (lowest y) at the bottom."""
    box = page.locator("#map").bounding_box()
    rows, cols = grid.shape
    return (box["x"] + (col + 0.5) * box["width"] / cols, box["y"] + (rows - 1 - row + 0.5) * box["height"] / rows)


def test_rectangle_fix_in_chromium(browser, tmp_path):
    from binseg.relabel.app import EditorServer

    dataset = make_dataset(tmp_path / "data", num_scans=3)
    before = read_scan(scan_dir(dataset, 0))
    with EditorServer(dataset, port=0) as server:
        grid = server.app.state.store.view("000000").grid
        page = browser.new_page(viewport={"width": 1100, "height": 760})
        errors = []
        page.on("pageerror", lambda error: errors.append(str(error)))
        page.goto(server.url)
        page.wait_for_function("document.getElementById('status').textContent === 'loaded'", timeout=15000)
        assert "reviewed 0 / 3" in page.inner_text("#reviewed")
        assert "scan 000000 (1 / 3)" in page.inner_text("#scan-title")
        _screenshot(page, tmp_path, "before")

        # Drag over the falsely labelled patch, one cell beyond it on each side (the rectangle only turns
        # workpiece into background, so the floor around it is unaffected).
        rows, cols = patch_cells(grid)
        start = _client_xy(page, grid, rows[0] - 1, cols[0] - 1)
        end = _client_xy(page, grid, rows[1] + 1, cols[1] + 1)
        page.mouse.move(*start)
        page.mouse.down()
        page.mouse.move((start[0] + end[0]) / 2, (start[1] + end[1]) / 2, steps=4)
        page.mouse.move(*end, steps=4)
        _screenshot(page, tmp_path, "dragging")
        page.mouse.up()
        assert "unsaved: 1 edit" in page.inner_text("#status")
        # Undo and redo through the keyboard, then save with S.
        page.keyboard.press("Control+z")
        assert page.inner_text("#status") == "no edits"
        page.keyboard.press("Control+y")
        page.keyboard.press("s")
        page.wait_for_function("document.getElementById('status').textContent.startsWith('saved')", timeout=15000)
        assert "reviewed 1 / 3" in page.inner_text("#reviewed")
        screenshot = _screenshot(page, tmp_path, "after")
        assert screenshot.stat().st_size > 10_000

        # Next scan with the arrow key, a brush stroke with Shift (paints workpiece), undone again.
        page.keyboard.press("ArrowRight")
        page.wait_for_function("document.getElementById('scan-title').textContent.includes('000001')", timeout=15000)
        page.keyboard.press("b")
        page.keyboard.down("Shift")
        page.mouse.move(*_client_xy(page, grid, 5, 5))
        page.mouse.down()
        page.mouse.move(*_client_xy(page, grid, 5, 9), steps=3)
        page.mouse.up()
        page.keyboard.up("Shift")
        assert "unsaved: 1 edit" in page.inner_text("#status")
        page.keyboard.press("z")
        assert errors == []

    after = read_scan(scan_dir(dataset, 0))
    points = after.flat_points
    assert after.meta["label_source"] == "manual" and after.meta["reviewed"] is True
    assert (after.flat_labels[_inside(points, FALSE_PATCH)] == BACKGROUND).all()
    assert (after.flat_labels[_inside(points, PLATE)] == WORKPIECE).all()
    assert ((after.flat_labels != before.flat_labels) == _inside(points, FALSE_PATCH)).all()
    manual = read_label_map(label_map_path(scan_dir(dataset, 0), "manual"))
    automatic = read_label_map(label_map_path(scan_dir(dataset, 0), "auto"))
    np.testing.assert_array_equal(manual.point_labels, after.flat_labels)
    np.testing.assert_array_equal(automatic.point_labels, before.flat_labels)
    # The scan that was only browsed and brushed-then-undone is untouched on disk.
    assert read_scan(scan_dir(dataset, 1)).meta["label_source"] == "auto"
    assert not label_map_path(scan_dir(dataset, 1), "manual").exists()
