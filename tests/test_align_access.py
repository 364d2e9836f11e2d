"""The alignment app is closed to foreign clients, and one at a time per object.

Real websocket clients (the `websockets` package viser uses) and plain HTTP requests against a
running app: without the session token, with a wrong one, from another site's page (Origin) or
through a DNS-rebinding name (Host) they are refused at the handshake; with the token they get the
scene. A second app or an `align --auto` on the same object is refused in one line naming the
first. Several clients pressing Undo and frame buttons at once never leave a malformed or stale
alignment.autosave.json.
"""

from __future__ import annotations

import http.client
import json
import os
import subprocess
import sys
import threading
from collections.abc import Iterator

import numpy as np
import pytest
import viser
import websockets.exceptions
import websockets.sync.client
from test_align_capture import epsom  # noqa: F401

from enroll.align.access import Gate, check_address, exposure_warning
from enroll.align.app import AlignApp
from enroll.align.state import AUTOSAVE_FILE, parse_alignment
from enroll.dataset import ObjectDir
from enroll.errors import EnrollError
from enroll.geometry import make_T

PROTOCOL = f"viser-v{viser.__version__}"
ROUNDS = 80  # of three clients' bursts of clicks; the old code left a stale file in ~4 %


@pytest.fixture(scope="module")
def app(epsom: ObjectDir) -> Iterator[AlignApp]:  # noqa: F811
    a = AlignApp(epsom, port=0)
    a.start()
    try:
        yield a
    finally:
        a.stop()


def _ws(app: AlignApp, query: str = "", **kwargs) -> websockets.sync.client.ClientConnection:
    return websockets.sync.client.connect(
        f"ws://127.0.0.1:{app.port}/{query}",
        subprotocols=[PROTOCOL],
        proxy=None,
        open_timeout=10,
        **kwargs,
    )


def _refused(app: AlignApp, query: str = "", **kwargs) -> str:
    with pytest.raises(websockets.exceptions.InvalidStatus) as e:
        _ws(app, query, **kwargs).close()
    assert e.value.response.status_code == 403
    return e.value.response.body.decode()


def _gets_scene(app: AlignApp, query: str = "", **kwargs) -> None:
    with _ws(app, query, **kwargs) as ws:
        first = ws.recv(timeout=10)  # the scene's messages begin at once
        assert isinstance(first, bytes) and len(first) > 0


def test_websocket_needs_the_token(app: AlignApp) -> None:
    assert "token" in _refused(app)
    assert "token" in _refused(app, "?token=" + "x" * len(app.token))
    assert "token" in _refused(app, "?token=")
    _gets_scene(app, f"?token={app.token}")


def test_websocket_refuses_a_foreign_origin(app: AlignApp) -> None:
    own = f"http://127.0.0.1:{app.port}"
    for foreign in ("http://evil.example", f"http://localhost:{app.port + 1}", "null"):
        assert "Origin" in _refused(app, f"?token={app.token}", origin=foreign)
    _gets_scene(app, f"?token={app.token}", origin=own)


def test_browser_cookie_carries_the_token(app: AlignApp) -> None:
    """The page's first load (with ?token=) sets the cookie its websocket then sends."""
    c = http.client.HTTPConnection("127.0.0.1", app.port, timeout=10)
    c.request("GET", "/")
    r = c.getresponse()
    assert r.status == 403 and b"token" in r.read()
    c.request("GET", f"/?token={app.token}")
    r = c.getresponse()
    body = r.read()
    assert r.status == 200 and b"<html" in body.lower()
    cookie = r.getheader("Set-Cookie")
    assert cookie is not None and "HttpOnly" in cookie and "SameSite=Strict" in cookie
    name_value = cookie.split(";")[0]
    assert name_value == f"{Gate.cookie_name(app.port)}={app.token}"
    own = f"http://127.0.0.1:{app.port}"
    _gets_scene(app, origin=own, additional_headers={"Cookie": name_value})
    wrong = f"{Gate.cookie_name(app.port)}=nottheone"
    _refused(app, origin=own, additional_headers={"Cookie": wrong})
    # another app's cookie (another port) is not this one's
    other = f"{Gate.cookie_name(app.port + 1)}={app.token}"
    _refused(app, origin=own, additional_headers={"Cookie": other})


def test_dns_rebinding_host_refused(app: AlignApp) -> None:
    """A page at evil.example:PORT that rebinds its name to 127.0.0.1 sends Host evil.example."""
    for host in (f"evil.example:{app.port}", f"127.0.0.1:{app.port + 1}"):
        c = http.client.HTTPConnection("127.0.0.1", app.port, timeout=10)
        c.request("GET", f"/?token={app.token}", headers={"Host": host})
        r = c.getresponse()
        assert r.status == 403 and b"Host" in r.read()


def test_binding_beyond_loopback_warns() -> None:
    assert exposure_warning(check_address("127.0.0.1", 0)) is None
    assert exposure_warning(check_address("localhost", 0)) is None
    everywhere = check_address("0.0.0.0", 0)
    assert not everywhere.loopback
    w = exposure_warning(everywhere)
    assert w is not None and "other machines" in w and "overwrite" in w
    with pytest.raises(EnrollError, match="every network interface"):
        check_address("", 0)


def _enroll(*argv: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "enroll.cli", *argv],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "COLUMNS": "200"},
    )


def test_second_app_and_auto_refused_while_one_runs(app: AlignApp) -> None:
    root, name = str(app.obj.root), app.obj.name
    for extra in ([], ["--auto"]):
        r = _enroll("align", "--root", root, "--object", name, "--port", "0", *extra)
        assert r.returncode == 1, (r.stdout, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
        assert f"in use by another enroll align (pid {os.getpid()}" in lines[0], lines[0]


def test_concurrent_undo_and_frame_buttons_keep_the_autosave_whole(app: AlignApp) -> None:
    """Three clients pressing Undo / Z up / Origin at centre and dragging, another reading the
    autosave: every read parses, and whenever they pause the file is the state's last word (an
    autosave written outside the state's lock lets an older state land last)."""
    path = app.obj.path / AUTOSAVE_FILE
    for _ in range(5):  # something to undo
        app._guard(app._z_up)
    stop = threading.Event()
    reads, bad, stale = [0], [], []

    def reader() -> None:
        while not stop.is_set():
            try:
                text = path.read_text()
            except FileNotFoundError:
                continue
            reads[0] += 1
            try:
                parse_alignment(json.loads(text))
            except Exception as e:  # noqa: BLE001 (any failure to read is the bug)
                bad.append(repr(e)[:200])

    def drag(k: int, i: int):
        # a gizmo released somewhere new, so that every state differs from the last
        T = make_T(np.eye(3), [0.001 * i, 0.01 * k, 0.0])
        return lambda: app.state.set_pose("seq_001", T)

    def clicker(r: int, k: int) -> None:
        for i in range(4):
            action = (app._undo, drag(k, 4 * r + i), app._z_up, app._center)[(i + k) % 4]
            app._guard(action)

    rt = threading.Thread(target=reader)
    rt.start()
    for r in range(ROUNDS):
        threads = [threading.Thread(target=clicker, args=(r, k)) for k in range(3)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        saved = parse_alignment(json.loads(path.read_text())).T_obj_plate
        now = app.state.T_obj_plate()
        if not all(np.allclose(saved[n], T, atol=1e-9) for n, T in now.items()):
            stale.append(r)
    stop.set()
    rt.join()
    assert reads[0] > 50, reads
    assert not bad, f"{len(bad)} of {reads[0]} reads malformed: {bad[:3]}"
    assert not stale, f"after {len(stale)} of {ROUNDS} rounds the autosave was an older state"
