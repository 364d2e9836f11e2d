"""The `enroll` command as a user meets it: one-line errors, exit codes, a mock run end to end."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from enroll.cli import main
from enroll.dataset import ObjectDir

SMALL = ["--backend", "mock", "--width", "160", "--height", "120"]


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("name", ["../evil", "a/b", "..", "has space"])
def test_unsafe_object_names_are_refused_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str
) -> None:
    code, out, err = _run(
        capsys, "capture", "--object", name, "--root", str(tmp_path), *SMALL, "--yes"
    )
    assert code == 1
    assert "invalid object name" in err and "Traceback" not in err + out
    assert list(tmp_path.iterdir()) == []


def test_no_real_rig_suggests_the_mock(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = _run(
        capsys, "capture", "--object", "epsom_salts", "--root", str(tmp_path), "--yes"
    )
    assert code == 1
    assert "--backend mock" in err and "Traceback" not in err


def test_unknown_demo_object_names_the_demos(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, _, err = _run(capsys, "capture", "--object", "teapot", "--root", str(tmp_path), *SMALL)
    assert code == 1
    assert "epsom_salts" in err and "--model" in err and "Traceback" not in err


def test_mock_capture_then_info(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = [
        "capture",
        "--object",
        "hand_weight",
        "--root",
        str(tmp_path),
        *SMALL,
        "--sequences",
        "1",
        "--views",
        "3",
    ]
    code, out, err = _run(capsys, *args)
    assert code == 0, err
    assert "seq_000" in out
    assert len(ObjectDir(tmp_path, "hand_weight").sequence(0).record().views) == 3

    code, _, err = _run(capsys, *args)  # again: refused, the data is kept
    assert code == 1 and "--overwrite" in err

    code, out, _ = _run(capsys, "info", "--root", str(tmp_path))
    assert code == 0
    assert "hand_weight" in out and "not calibrated" in out


def test_clouds_of_an_unknown_object_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, _, err = _run(capsys, "clouds", "--object", "nothing", "--root", str(tmp_path))
    assert code == 1 and "no complete sequence" in err and "Traceback" not in err


def test_info_on_an_empty_root(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _run(capsys, "info", "--root", str(tmp_path / "nothing"))
    assert code == 0 and "no objects enrolled yet" in out


def test_help_explains_every_command(capsys: pytest.CaptureFixture[str]) -> None:
    for cmd in ["calibrate", "capture", "clouds", "info"]:
        with pytest.raises(SystemExit) as e:
            main([cmd, "--help"])
        assert e.value.code == 0
        assert "--root" in capsys.readouterr().out


def test_board_image_is_written_for_printing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from enroll.dataset import read_png

    code, out, _ = _run(capsys, "calibrate", "--board-image", str(tmp_path / "board.png"))
    assert code == 0 and "print it at" in out
    img = read_png(tmp_path / "board.png")
    assert img.ndim == 3 and min(img.shape[:2]) > 1000  # ~300 dpi
    assert not (tmp_path / "rig.json").exists()


def test_mock_calibration_then_capture_uses_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import numpy as np

    rig = ["--backend", "mock"]  # 640x480: the board needs the pixels
    code, out, err = _run(capsys, "calibrate", "--root", str(tmp_path), "--angles", "12", *rig)
    assert code == 0, err
    assert (tmp_path / "rig.json").exists() and "reprojection RMS" in out

    code, _, err = _run(
        capsys,
        "capture",
        "--object",
        "epsom_salts",
        "--root",
        str(tmp_path),
        *rig,
        "--sequences",
        "1",
        "--views",
        "3",
    )
    assert code == 0, err
    seq = ObjectDir(tmp_path, "epsom_salts").sequence(0)
    T = seq.record().T_cam_table_array
    T_true = np.array(seq.load_ground_truth()["T_cam_table"])
    assert T is not None and np.abs(T[:3, 3] - T_true[:3, 3]).max() < 0.002
    assert (seq.path / "cloud.ply").exists()
    (seq.path / "cloud.ply").unlink()
    code, out, err = _run(capsys, "clouds", "--object", "epsom_salts", "--root", str(tmp_path))
    assert code == 0, err
    assert (seq.path / "cloud.ply").exists() and "no alignment.json yet" in out

    # another camera (a different simulated lens) must not use this calibration
    code, _, err = _run(
        capsys,
        "capture",
        "--object",
        "hand_weight",
        "--root",
        str(tmp_path),
        "--backend",
        "mock",
        "--width",
        "160",
        "--height",
        "120",
        "--sequences",
        "1",
        "--views",
        "2",
    )
    assert code == 1 and "another camera" in err


def _maps(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return ""


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="reads /proc/PID/maps")
@pytest.mark.parametrize("loading", ["numpy", "open3d"])
def test_ctrl_c_while_the_command_starts_is_one_line(tmp_path: Path, loading: str) -> None:
    """A Ctrl-C while the CLI's libraries load (seconds on a busy machine) is one line; the
    entry point must import the CLI inside its handler. The signal goes once the library
    `loading` is mapped into the process, so it lands inside that import whatever the
    machine's speed (before it, Python's own start-up has no handler of enroll's to run)."""
    run = subprocess.Popen(
        [sys.executable, "-m", "enroll", "info", "--root", str(tmp_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    t = time.monotonic()
    while loading not in _maps(run.pid) and run.poll() is None and time.monotonic() - t < 60:
        time.sleep(0.002)
    assert run.poll() is None, "the command ended before it was interrupted"
    run.send_signal(signal.SIGINT)
    _, e = run.communicate(timeout=60)
    # 130, or death by SIGINT itself (what a shell also shows as 130): CPython re-raises the
    # signal at exit when it interrupted Python code run from C (pybind11's py::exec while
    # open3d loads), even though enroll handled it
    assert run.returncode in (130, -signal.SIGINT), e
    assert "Traceback" not in e and len(e.strip().splitlines()) == 1, e
