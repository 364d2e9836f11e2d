"""`enroll align` given bad input: one line each, never a traceback (issue 17).

--port outside 0-65535, an empty or unresolvable --host, a port in use, an object that does not
exist, a read-only root under --auto; and --port 0 / --host 0.0.0.0 print the port really bound
(and the warning), as a user running the command sees them.
"""

from __future__ import annotations

import http.client
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from disks import fill, small_disk
from test_align_capture import epsom  # noqa: F401

from enroll.cli import main
from enroll.dataset import ObjectDir
from enroll.symmetry import SymmetrySpec


def _one_line_error(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    code = main(list(argv))
    out, err = capsys.readouterr()
    assert code == 1, (out, err)
    assert "Traceback" not in out + err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


@pytest.mark.parametrize("port", ["-1", "70000", "65536"])
def test_port_out_of_range(capsys, tmp_path: Path, port: str) -> None:
    line = _one_line_error(
        capsys, "align", "--root", str(tmp_path), "--object", "cup", "--port", port
    )
    assert f"--port {port} is not a port" in line


def test_unresolvable_host_is_not_port_in_use(capsys, tmp_path: Path) -> None:
    line = _one_line_error(
        capsys,
        "align",
        "--root",
        str(tmp_path),
        "--object",
        "cup",
        "--host",
        "no-such-host.invalid",
    )
    assert "no-such-host.invalid" in line and "does not resolve" in line and "in use" not in line


def test_empty_host_refused(capsys, tmp_path: Path) -> None:
    line = _one_line_error(
        capsys, "align", "--root", str(tmp_path), "--object", "cup", "--host", ""
    )
    assert "every network interface" in line and "0.0.0.0" in line


def test_port_in_use(capsys, tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        line = _one_line_error(
            capsys, "align", "--root", str(tmp_path), "--object", "cup", "--port", str(port)
        )
    assert f"port {port} on 127.0.0.1 is in use" in line


def test_missing_object_refused_and_not_created(capsys, tmp_path: Path) -> None:
    for extra in ([], ["--auto"]):
        line = _one_line_error(
            capsys, "align", "--root", str(tmp_path), "--object", "cup", "--port", "0", *extra
        )
        assert "no object cup" in line
    assert not (tmp_path / "cup").exists()


@pytest.mark.parametrize("host", ["127.0.0.1", "0.0.0.0"])
def test_port_0_prints_the_port_bound(epsom: ObjectDir, host: str) -> None:  # noqa: F811
    """The link printed names the port the OS gave, and opens the app there; beyond loopback
    a warning names the risk first."""
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "enroll.cli",
            "align",
            "--root",
            str(epsom.root),
            "--object",
            epsom.name,
            "--port",
            "0",
            "--host",
            host,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "COLUMNS": "80"},  # narrow: the link must not wrap all the same
    )
    try:
        line = ""
        deadline = time.time() + 120
        while "serving" not in line and time.time() < deadline:
            line = p.stdout.readline()
            assert line or p.poll() is None, p.stderr.read()
        m = re.search(r"http://127\.0\.0\.1:(\d+)/\?token=([\w-]+)", line)
        assert m, line
        port, token = int(m.group(1)), m.group(2)
        assert port != 0
        c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        c.request("GET", f"/?token={token}")
        assert c.getresponse().status == 200
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=60)
        assert p.returncode == 0, err
        assert "stopped" in out
        warned = "reachable from other machines" in err
        assert warned == (host == "0.0.0.0"), err
        assert "Traceback" not in err
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def test_auto_on_read_only_root(capsys, epsom: ObjectDir, tmp_path: Path) -> None:  # noqa: F811
    size_kb = sum(f.stat().st_size for f in epsom.path.rglob("*") if f.is_file()) // 1024
    with small_disk(tmp_path, size_kb * 2 + 1024) as disk:
        shutil.copytree(epsom.path, disk / epsom.name)
        r = subprocess.run(["mount", "-o", "remount,ro", str(disk)], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        line = _one_line_error(
            capsys, "align", "--auto", "--root", str(disk), "--object", epsom.name
        )
    assert "Read-only file system" in line and epsom.name in line
    # refused at the start (the folder's lock), not after minutes of registration at the save
    assert "alignment.json" not in line


def test_save_on_a_full_disk_keeps_the_old_model(epsom: ObjectDir, tmp_path: Path) -> None:  # noqa: F811
    """model.ply is written by open3d: on a full disk the old file stays, whole, and the error
    names it; no temporary file is left."""
    from enroll.align.save import save_alignment
    from enroll.align.state import AlignmentState, read_alignment_file
    from enroll.errors import StorageError

    size_kb = sum(f.stat().st_size for f in epsom.path.rglob("*") if f.is_file()) // 1024
    with small_disk(tmp_path, size_kb + 4096) as disk:
        shutil.copytree(epsom.path, disk / epsom.name)
        obj = ObjectDir(disk, epsom.name)
        names = [s.path.name for s in obj.sequences()]
        state = AlignmentState(names, names[0], obj.path)
        state.autosave_enabled = False
        save_alignment(obj, state)
        model = obj.path / "model.ply"
        old = model.read_bytes()
        assert len(old) > 64 * 1024  # more than the room left below
        state.set_symmetry(SymmetrySpec.parse("z:2"))
        fill(obj.path, leave_bytes=32 * 1024)  # room for alignment.json, not for model.ply
        with pytest.raises(StorageError, match="model.ply"):
            save_alignment(obj, state)
        assert model.read_bytes() == old
        assert read_alignment_file(obj.path / "alignment.json").symmetry.describe() != "none"
        assert not list(obj.path.glob(".enroll-tmp-*"))
