"""The alignment app in a real headless Chromium: it loads and connects through the link with
its token, Auto-align then Save write an alignment.json meeting the bar, a mouse drag on a
gizmo's arrow moves that sequence, and Undo takes it back."""

from __future__ import annotations

import os
import shutil
import socket
import time
from pathlib import Path

import numpy as np
import pytest
from test_align_capture import epsom  # noqa: F401

from enroll.align.access import check_address
from enroll.align.app import GIZMO_SCALE, AlignApp
from enroll.align.state import read_alignment_file
from enroll.align.truth import relative_error, true_T_obj_plate
from enroll.dataset import ObjectDir
from enroll.devices.mock import demo_mesh
from enroll.errors import EnrollError
from enroll.geometry import inv_T, make_T
from enroll.symmetry import SymmetrySpec
from tests.browser import ARGS, CHROMIUM, needs_chromium


def project(X: np.ndarray, camera, box: dict) -> tuple[float, float]:
    """Pixel (x, y) on the page of world point X (3,) seen by a viser client's camera (vertical
    field of view `fov`, looking from `position` at `look_at`, `up_direction` up) in a canvas
    at `box` (playwright bounding box)."""
    P, L, U = (
        np.asarray(v, np.float64) for v in (camera.position, camera.look_at, camera.up_direction)
    )
    back = (P - L) / np.linalg.norm(P - L)
    right = np.cross(U, back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    d = np.asarray(X, np.float64) - P
    depth = -d @ back
    f = 1.0 / np.tan(camera.fov / 2)
    ndc_x = f * (d @ right) / depth * box["height"] / box["width"]
    ndc_y = f * (d @ up) / depth
    return box["x"] + (ndc_x + 1) / 2 * box["width"], box["y"] + (1 - ndc_y) / 2 * box["height"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait(cond, timeout: float = 30.0) -> None:
    t = time.time()
    while not cond():
        if time.time() - t > timeout:
            raise AssertionError("timed out")
        time.sleep(0.1)


def _shot(page, tmp_path: Path, name: str) -> None:
    p = tmp_path / name
    page.screenshot(path=str(p))
    if os.environ.get("ENROLL_ARTIFACTS"):
        d = Path(os.environ["ENROLL_ARTIFACTS"])
        d.mkdir(parents=True, exist_ok=True)
        shutil.copy(p, d / name)


@needs_chromium
def test_app_auto_align_save_undo_in_chromium(epsom: ObjectDir, tmp_path: Path) -> None:  # noqa: F811
    from playwright.sync_api import sync_playwright

    (epsom.path / "alignment.json").unlink(missing_ok=True)
    port = _free_port()
    app = AlignApp(epsom, port=port)
    url = app.start()
    try:
        with pytest.raises(EnrollError, match="in use"):
            check_address("127.0.0.1", port)
        assert url == f"http://127.0.0.1:{port}/?token={app.token}"
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            page = browser.new_page(viewport={"width": 1000, "height": 700})
            page.goto(url)
            page.get_by_text("Connected").wait_for(timeout=20000)
            before = app.state.T_ref("seq_001")
            page.get_by_role("button", name="Auto-align").click()
            _wait(lambda: "auto-aligned" in app.message.content)
            page.get_by_role("button", name="Save").click()
            _wait(
                lambda: (epsom.path / "alignment.json").exists() and "saved" in app.message.content
            )
            _shot(page, tmp_path, "align_after_save.png")
            rec = read_alignment_file(epsom.path / "alignment.json")
            truth = {s.path.name: true_T_obj_plate(s) for s in epsom.sequences()}
            c = demo_mesh(epsom.name).vertices.mean(0)
            for n in ("seq_001", "seq_002"):
                T_ref_s = inv_T(rec.T_obj_plate["seq_000"]) @ rec.T_obj_plate[n]
                e = relative_error(T_ref_s, truth["seq_000"], truth[n], SymmetrySpec(), c)
                assert e.rot_deg < 2.0 and e.trans_mm < 3.0, (n, e)
            # a drag on the sequence's gizmo: its x arrow, seen from straight above
            app.state.set_pose("seq_001", make_T(np.eye(3), [0.25, 0.0, 0.0]))
            app._sync()
            placed = app.state.T_ref("seq_001")
            G = np.asarray(app.controls["seq_001"].position, np.float64)  # the gizmo's origin
            client = next(iter(app.server.get_clients().values()))
            client.camera.up_direction = (0.0, 1.0, 0.0)
            client.camera.position = tuple(G + [0.0, 0.0, 0.6])
            client.camera.look_at = tuple(G)
            # the browser reports its camera back once it has moved there
            _wait(lambda: np.allclose(client.camera.position, G + [0, 0, 0.6], atol=1e-3))
            time.sleep(2.5)  # and its camera controls have settled (they ease into a new view)
            _shot(page, tmp_path, "align_before_drag.png")
            box = page.locator("canvas").first.bounding_box()
            u, v = project(G + [0.8 * GIZMO_SCALE, 0.0, 0.0], client.camera, box)
            # hover first, and give a loaded software renderer time to see each event
            page.mouse.move(u - 5, v)
            page.mouse.move(u, v, steps=3)
            time.sleep(0.3)
            page.mouse.down()
            time.sleep(0.3)
            for k in range(1, 11):
                page.mouse.move(u + 6 * k, v)
                time.sleep(0.1)
            page.mouse.up()
            _shot(page, tmp_path, "align_drag_end.png")
            _wait(lambda: app.state.T_ref("seq_001")[0, 3] > placed[0, 3] + 0.03)
            moved = app.state.T_ref("seq_001")
            # 60 px at 0.6 m under a 75 degree field of view: about 8 cm along x, nothing else
            assert 0.05 < moved[0, 3] - placed[0, 3] < 0.11
            np.testing.assert_allclose(moved[1:3, 3], placed[1:3, 3], atol=2e-3)
            np.testing.assert_allclose(moved[:3, :3], np.eye(3), atol=1e-6)
            _shot(page, tmp_path, "align_after_drag.png")
            page.get_by_role("button", name="Undo").click()
            _wait(lambda: "undone" in app.message.content)
            np.testing.assert_allclose(app.state.T_ref("seq_001"), placed)
            page.get_by_role("button", name="Undo").click()  # the placement
            page.get_by_role("button", name="Undo").click()  # Auto-align
            _wait(lambda: np.allclose(app.state.T_ref("seq_001"), before))
            browser.close()
    finally:
        app.stop()
