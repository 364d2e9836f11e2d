"""The alignment app in a real headless Chromium, on a symmetric object (hand_weight,
z:continuous,x:2 about its bar): Auto-align then Save write the margins `align --auto` writes
for the same capture, and a frame button then Save write a symmetry the saved model keeps."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_align_browser import _free_port, _shot, _wait
from test_align_capture import small_capture
from test_align_frame import symmetry_error_mm

from enroll.align.app import AlignApp
from enroll.align.auto import ambiguous, run_auto
from enroll.align.state import ALIGNMENT_FILE, AUTOSAVE_FILE, read_alignment_file
from enroll.dataset import ObjectDir
from tests.browser import ARGS, CHROMIUM, needs_chromium


@pytest.fixture(scope="module")
def weight(tmp_path_factory: pytest.TempPathFactory) -> ObjectDir:
    return small_capture(tmp_path_factory, "hand_weight")


@needs_chromium
def test_app_saves_the_margins_of_align_auto_and_a_symmetry_true_after_frame_buttons(
    weight: ObjectDir, tmp_path: Path
) -> None:
    from playwright.sync_api import sync_playwright

    auto = run_auto(weight, save=False).state.snapshot  # writes nothing
    for name in (ALIGNMENT_FILE, AUTOSAVE_FILE):
        (weight.path / name).unlink(missing_ok=True)
    app = AlignApp(weight, port=_free_port())
    url = app.start()
    saved = weight.path / ALIGNMENT_FILE

    def click(page, button: str, says: str) -> None:
        app.message.content = ""
        page.get_by_role("button", name=button).click()
        _wait(lambda: says in app.message.content, timeout=120)

    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            page = browser.new_page(viewport={"width": 1000, "height": 700})
            page.goto(url)
            page.get_by_text("Connected").wait_for(timeout=20000)
            click(page, "Auto-align", "auto-aligned")
            warned = "ambiguous" in app.message.content
            click(page, "Save", "saved")
            rec = read_alignment_file(saved)
            # the same capture, the same numbers as --auto, and the same warning
            for n in ("seq_001", "seq_002"):
                assert rec.fits[n].margin == pytest.approx(auto.fits[n].margin, abs=1e-12), n
            assert warned == bool(ambiguous(auto.fits))
            assert rec.symmetry.describe() == auto.symmetry.describe() == "z:continuous,x:2"
            assert symmetry_error_mm(weight) <= 2.0
            aligned = app.state.snapshot
            for button, says in (("Principal axes", "principal axes"), ("Z up", "z up")):
                click(page, button, says)
                click(page, "Save", "saved")
                _shot(page, tmp_path, f"align_{says.replace(' ', '_')}_saved.png")
                rec = read_alignment_file(saved)
                assert symmetry_error_mm(weight) <= 2.0, (button, rec.symmetry.describe())
                # and the frame did turn: the bar is no longer the saved z
                assert rec.symmetry.describe() != "z:continuous,x:2", button
                click(page, "Undo", "undone")
                np.testing.assert_array_equal(app.state.snapshot.T_ref_obj, aligned.T_ref_obj)
                assert app.state.snapshot.symmetry == aligned.symmetry
            browser.close()
    finally:
        app.stop()
