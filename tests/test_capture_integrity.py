"""One writer per object folder, and damaged sequences that are errors rather than gaps: two real
`enroll capture` processes on the mock rig, and sequence folders edited as a lab might."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from enroll.capture.capture import CaptureConfig
from enroll.capture.session import run_capture
from enroll.cli import main
from enroll.dataset import ObjectDir
from enroll.devices.select import RigOptions
from enroll.errors import StorageError

REPO = Path(__file__).resolve().parent.parent
SMALL = ["--backend", "mock", "--width", "160", "--height", "120"]


def _enroll(*argv: str) -> list[str]:
    return [sys.executable, "-m", "enroll.cli", *argv]


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}


def _capture_args(root: Path, *extra: str) -> list[str]:
    return ["capture", "--object", "epsom_salts", "--root", str(root), *SMALL, "--yes", *extra]


def _wait_for_lock(lock: Path, pid: int, proc: subprocess.Popen, timeout_s: float = 60) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        assert proc.poll() is None, proc.communicate()
        try:
            if json.loads(lock.read_text() or "{}").get("pid") == pid:
                return
        except (OSError, ValueError):
            pass
        time.sleep(0.05)
    raise AssertionError(f"{lock} never named pid {pid}")


def _assert_whole(obj: ObjectDir, n: int) -> None:
    seqs = obj.sequences()
    assert [s.index for s in seqs] == list(range(n))
    for s in seqs:
        assert s.checked_record() is not None  # every file it lists is there


def test_a_second_writer_of_an_object_is_refused_naming_the_first(tmp_path: Path) -> None:
    # The first capture runs ~15 s (3 sequences of 10 views at 160x120); each second writer
    # starts while it runs and must be refused in one line, before it deletes or writes anything.
    first = subprocess.Popen(
        _enroll(*_capture_args(tmp_path, "--sequences", "3", "--views", "10")),
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        _wait_for_lock(tmp_path / "epsom_salts" / ".enroll.lock", first.pid, first)
        for extra in (
            [],
            ["--resume"],
            ["--overwrite"],
        ):
            second = subprocess.run(
                _enroll(*_capture_args(tmp_path, "--sequences", "3", "--views", "10", *extra)),
                env=_env(),
                capture_output=True,
                text=True,
                timeout=120,
            )
            assert first.poll() is None, "the first capture ended before the second was tried"
            assert second.returncode == 1, (extra, second.stdout, second.stderr)
            assert "Traceback" not in second.stderr
            assert f"in use by another enroll capture (pid {first.pid}" in second.stderr, extra
        clouds = subprocess.run(
            _enroll("clouds", "--object", "epsom_salts", "--root", str(tmp_path)),
            env=_env(),
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert first.poll() is None, "the first capture ended before clouds was tried"
        assert clouds.returncode == 1 and f"(pid {first.pid}" in clouds.stderr, clouds.stderr
        out, err = first.communicate(timeout=300)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    assert first.returncode == 0, err
    _assert_whole(ObjectDir(tmp_path, "epsom_salts"), 3)


# ------------------------------------------------------------------ damaged sequences


@pytest.fixture(scope="module")
def captured(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A root with epsom_salts captured in 2 sequences of 3 views (uncalibrated mock)."""
    root = tmp_path_factory.mktemp("captured")
    assert main(_capture_args(root, "--sequences", "2", "--views", "3")) == 0
    return root


@pytest.fixture
def root(captured: Path, tmp_path: Path) -> Path:
    shutil.copytree(captured, tmp_path / "r")
    return tmp_path / "r"


def _garble(root: Path) -> Path:
    f = root / "epsom_salts" / "seq_001" / "sequence.json"
    f.write_text(f.read_text()[:-40])  # cut short, as a crashed editor leaves it
    return f


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_resume_refuses_to_delete_a_sequence_whose_record_is_garbled(
    root: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = _garble(root)
    images = sorted((f.parent / "color").iterdir())
    code, out, err = _run(
        capsys, *_capture_args(root, "--sequences", "2", "--views", "3", "--resume")
    )
    assert code == 1 and "Traceback" not in err, (out, err)
    assert str(f) in " ".join(err.split()) and "--resume in a terminal (it asks first)" in err
    assert sorted((f.parent / "color").iterdir()) == images  # nothing deleted
    assert not (root / "epsom_salts" / "seq_001.partial").exists()


def test_resume_replaces_a_damaged_sequence_once_the_user_agrees(root: Path) -> None:
    _garble(root)
    (root / "epsom_salts" / "alignment.json").write_text("{}")  # aligned before the damage
    config = CaptureConfig(object="epsom_salts", root=root, sequences=2, views=3, resume=True)
    opts = RigOptions(backend="mock", width=160, height=120)
    asked: list[str] = []
    with pytest.raises(StorageError, match="seq_001 of epsom_salts is damaged"):
        run_capture(opts, config, lambda m: None, None, lambda q: asked.append(q) or False)
    assert asked and "seq_001" in asked[0] and "alignment.json" in asked[0]
    run = run_capture(opts, config, lambda m: None, None, lambda q: True)
    assert [s.index for s in run.result.captured] == [1]
    _assert_whole(ObjectDir(root, "epsom_salts"), 2)


def test_every_reader_names_a_garbled_sequence_record(
    root: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from enroll.align.views import load_object
    from enroll.synth.source import load_source

    f = _garble(root)
    obj = ObjectDir(root, "epsom_salts")
    for read in (obj.sequences, lambda: load_object(obj), lambda: load_source(root, obj.name)):
        with pytest.raises(StorageError, match=f"cannot read {f}"):
            read()
    code, out, err = _run(capsys, "clouds", "--object", "epsom_salts", "--root", str(root))
    assert code == 1 and "Traceback" not in err and str(f) in " ".join(err.split())

    code, out, err = _run(capsys, "info", "--root", str(root))
    assert code == 0, err
    text = " ".join(out.split())
    # the repair line, not the table's cell, which wraps at 80 columns
    assert f"needs repair: seq_001 of epsom_salts is damaged: cannot read {f}" in text
    assert "sequence(s): enroll capture" not in text  # not "capture --resume", which deleted it


def test_a_sequence_with_a_view_file_missing_is_not_complete(
    root: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    gone = root / "epsom_salts" / "seq_000" / "depth" / "002.png"
    gone.unlink()
    obj = ObjectDir(root, "epsom_salts")
    assert not obj.sequence(0).is_complete
    with pytest.raises(StorageError, match=f"missing file {gone}"):
        obj.sequences()
    from enroll.info import summarize_object

    s = summarize_object(obj)
    assert s.sequences == (1,) and s.damaged == (0,) and s.views == 3
    code, out, err = _run(
        capsys, *_capture_args(root, "--sequences", "2", "--views", "3", "--resume")
    )
    assert code == 1 and str(gone) in " ".join(err.split()), (out, err)
    assert (root / "epsom_salts" / "seq_000" / "color" / "002.png").exists()
