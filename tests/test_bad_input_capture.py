"""Bad input to capture, clouds, report, export, backgrounds and calibrate, as a user meets it:
one line each (an EnrollError), never a traceback, and nothing written that the input spoils."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from disks import fill, small_disk
from synth_helpers import synth_root

from enroll.cli import main

NAME = "epsom_salts"
SMALL = ["--backend", "mock", "--width", "160", "--height", "120"]


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _one_line_error(code: int, out: str, err: str) -> str:
    """The error line, with rich's wrapping undone; fails on a traceback or a success."""
    assert code == 1, (out, err)
    assert "Traceback" not in out + err
    lines = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(lines) == 1, err
    return " ".join(err[err.index("error:") :].split())


@pytest.fixture(scope="module")
def enrolled(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A calibrated, aligned mock root with its clouds, model cloud and a few shards."""
    from enroll.align.state import ALIGNMENT_FILE, read_alignment_file
    from enroll.clouds import Alignment, write_model_cloud
    from enroll.dataset import ObjectDir
    from enroll.synth.compositor import PoseConfig
    from enroll.synth.run import SynthConfig, synthesize

    root = synth_root(tmp_path_factory, "bad_input_capture")
    obj = ObjectDir(root, NAME)
    write_model_cloud(obj, Alignment(read_alignment_file(obj.path / ALIGNMENT_FILE).T_obj_plate))
    synthesize(SynthConfig(objects=(NAME,), root=root, n=8, pose=PoseConfig(crop=160), workers=1))
    return root


@contextmanager
def _mount(*args: str) -> Iterator[None]:
    if os.geteuid() != 0:
        pytest.skip("needs root to mount a read-only file system")
    subprocess.run(["mount", *args], check=True, capture_output=True)
    try:
        yield
    finally:
        subprocess.run(["umount", "-l", args[-1]], capture_output=True)


@pytest.fixture
def read_only_dir(tmp_path: Path) -> Iterator[Path]:
    """An empty folder on a read-only tmpfs (root ignores permission bits)."""
    d = tmp_path / "ro"
    d.mkdir()
    with _mount("-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(d)):
        yield d


@pytest.fixture
def read_only_root(enrolled: Path, tmp_path: Path) -> Iterator[Path]:
    """A read-only view (a bind mount) of a copy of the enrolled root."""
    src, d = tmp_path / "copy", tmp_path / "ro_root"
    shutil.copytree(enrolled, src)
    d.mkdir()
    with _mount("--bind", str(src), str(d)):
        subprocess.run(["mount", "-o", "remount,bind,ro", str(d)], check=True)
        yield d


# ------------------------------------------------------------------ read-only folders


def test_clouds_in_a_read_only_root_is_one_line(
    read_only_root: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = (read_only_root / NAME / "seq_000" / "cloud.ply").read_bytes()
    err = _one_line_error(*_run(capsys, "clouds", "--object", NAME, "--root", read_only_root))
    assert f"cannot write to {read_only_root / NAME}: Read-only file system" in err
    assert (read_only_root / NAME / "seq_000" / "cloud.ply").read_bytes() == before


@pytest.mark.parametrize("command", [["report"], ["export", "bop"]])
@pytest.mark.parametrize("sub", ["", "new"])
def test_report_and_export_into_a_read_only_folder_are_one_line(
    enrolled: Path,
    read_only_dir: Path,
    capsys: pytest.CaptureFixture[str],
    command: list[str],
    sub: str,
) -> None:
    out = read_only_dir / sub  # the folder itself, or a new one inside it
    err = _one_line_error(
        *_run(capsys, *command, "--object", NAME, "--root", enrolled, "--out", out)
    )
    assert f"cannot write {out}" in err or f"cannot write to {out}" in err
    assert "Read-only file system" in err


def test_backgrounds_render_into_a_read_only_root_is_one_line(
    read_only_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    err = _one_line_error(
        *_run(
            capsys, "backgrounds", "render", "--root", read_only_dir, "--n", "1",
            "--width", "64", "--height", "48",
        )
    )  # fmt: skip
    assert f"cannot write to {read_only_dir / 'backgrounds'}: Read-only file system" in err


# ------------------------------------------------------------------ records


def _copy(enrolled: Path, tmp_path: Path) -> Path:
    root = tmp_path / "r"
    shutil.copytree(enrolled, root, ignore=shutil.ignore_patterns("shards", "backgrounds"))
    return root


def test_a_sequence_json_without_camera_is_one_line_naming_it(
    enrolled: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = _copy(enrolled, tmp_path)
    f = root / NAME / "seq_001" / "sequence.json"
    d = json.loads(f.read_text())
    del d["camera"]
    f.write_text(json.dumps(d))
    err = _one_line_error(*_run(capsys, "clouds", "--object", NAME, "--root", root))
    assert f"{f} is not a valid sequence record: no 'camera'" in err
    code, out, err = _run(capsys, "info", "--root", root)
    assert code == 0, err
    assert f"{f} is not a valid sequence record: no 'camera'" in " ".join(out.split())


@pytest.mark.parametrize("class_id", ['"seven"', "1.5", "null", "true"])
def test_an_object_json_whose_class_id_is_not_an_int_is_one_line(
    enrolled: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], class_id: str
) -> None:
    root = _copy(enrolled, tmp_path)
    f = root / NAME / "object.json"
    d = json.loads(f.read_text())
    f.write_text(json.dumps({**d, "class_id": json.loads(class_id)}))
    expected = f"{f} is not a valid object record: class_id must be an integer"

    # another object's capture numbers its class after this one: refused before the rig moves
    args = ["capture", "--object", "mug", "--root", root, *SMALL, "--views", "2", "--yes"]
    err = _one_line_error(*_run(capsys, *args))
    assert expected in err
    assert not (root / "mug" / "object.json").exists()

    from enroll.errors import StorageError
    from enroll.synth.source import load_source

    with pytest.raises(StorageError, match="class_id must be an integer"):
        load_source(root, NAME)
    code, out, _ = _run(capsys, "info", "--root", root)
    assert code == 0 and expected in " ".join(out.split())


# ------------------------------------------------------------------ options


def test_backgrounds_render_width_0_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    err = _one_line_error(
        *_run(capsys, "backgrounds", "render", "--root", tmp_path, "--width", "0", "--n", "1")
    )
    assert "--width and --height must be positive (got 0x480)" in err
    assert not (tmp_path / "backgrounds").exists()


def test_backgrounds_with_a_root_that_is_a_file_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "datasets"
    f.write_text("not a folder")
    for argv in (
        ["render", "--n", "1", "--width", "64", "--height", "48"],
        ["add", str(tmp_path / "x.png")],
    ):
        if argv[0] == "add":
            import cv2
            import numpy as np

            cv2.imwrite(argv[1], np.zeros((8, 8, 3), np.uint8))
        err = _one_line_error(*_run(capsys, "backgrounds", *argv, "--root", f))
        assert f"--root {f} is not a folder" in err
    assert f.read_text() == "not a folder"


def test_calibrate_with_too_few_angles_says_what_to_give(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    err = _one_line_error(
        *_run(capsys, "calibrate", "--root", tmp_path, "--angles", "3", *SMALL, "--yes")
    )
    assert "--angles 3 is too few" in err and "--angles 12 or more" in err
    assert "n_return" not in err and "n_angles" not in err
    assert not (tmp_path / "rig.json").exists()


@pytest.mark.parametrize("option", ["--sequences", "--views"])
def test_an_absurd_count_is_refused_and_never_stored(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], option: str
) -> None:
    base = ["capture", "--object", "mug", "--root", tmp_path, *SMALL, "--yes"]
    assert _run(capsys, *base, "--sequences", "1", "--views", "2")[0] == 0
    before = (tmp_path / "mug" / "object.json").read_bytes()
    other = "--views" if option == "--sequences" else "--sequences"
    err = _one_line_error(*_run(capsys, *base, option, "1000000", other, "2", "--resume"))
    assert "--sequences must be at most 1000 and --views at most 1000" in err
    assert (tmp_path / "mug" / "object.json").read_bytes() == before
    err = _one_line_error(*_run(capsys, *base[:4], tmp_path / "new", *SMALL, option, "1001"))
    assert "at most 1000" in err and not (tmp_path / "new").exists()


# ------------------------------------------------------------------ a full disk


def _temps(folder: Path) -> list[Path]:
    return [p for p in folder.rglob(".enroll-tmp-*")]


@pytest.mark.parametrize("leave_kb", [0, 24])
def test_a_full_disk_during_clouds_keeps_the_old_clouds_byte_identical(
    enrolled: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], leave_kb: int
) -> None:
    with small_disk(tmp_path, 24 * 1024) as disk:
        shutil.copytree(enrolled / NAME, disk / NAME)
        clouds = sorted([*disk.rglob("cloud.ply"), *disk.rglob("model.ply")])
        assert len(clouds) == 3  # two sequences' cloud.ply and model.ply
        before = {p: p.read_bytes() for p in clouds}
        assert all(len(b) > 2 * leave_kb * 1024 for b in before.values())
        stale = disk / NAME / "seq_000" / ".enroll-tmp-cloud.ply.killed.ply"
        stale.write_bytes(b"left by a SIGKILLed writer")  # the run removes it, holding the lock
        fill(disk, leave_bytes=leave_kb * 1024)  # 24 KiB: the first cloud is written in part
        err = _one_line_error(*_run(capsys, "clouds", "--object", NAME, "--root", disk))
        assert f"cannot write {disk / NAME / 'seq_000' / 'cloud.ply'}" in err
        assert {p: p.read_bytes() for p in clouds} == before
        assert _temps(disk) == []


def test_a_full_disk_during_report_and_export_is_one_line_and_keeps_old_files(
    enrolled: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with small_disk(tmp_path, 4 * 1024) as disk:
        page = disk / "report" / "index.html"
        page.parent.mkdir()
        page.write_text("an older report")
        fill(disk)
        err = _one_line_error(
            *_run(capsys, "report", "--object", NAME, "--root", enrolled, "--out", page.parent)
        )
        assert "No space left on device" in err and f"cannot write {page.parent}" in err
        assert page.read_text() == "an older report"
        err = _one_line_error(
            *_run(
                capsys, "export", "bop", "--object", NAME, "--root", enrolled, "--out", disk / "ds"
            )
        )
        assert "No space left on device" in err and f"cannot write {disk / 'ds'}" in err
        assert _temps(disk) == []


def test_a_full_disk_during_backgrounds_render_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with small_disk(tmp_path, 256) as disk:
        fill(disk, leave_bytes=8 * 1024)
        args = ["backgrounds", "render", "--root", disk, "--n", "2", "--width", "96"]
        err = _one_line_error(*_run(capsys, *args, "--height", "72"))
        assert "No space left on device" in err
        assert not list((disk / "backgrounds").glob("scene_00000"))  # only whole scenes appear
        assert _temps(disk) == []


def test_a_full_disk_keeps_the_old_board_image(tmp_path: Path) -> None:
    from enroll.calib import write_board_image
    from enroll.errors import StorageError

    with small_disk(tmp_path, 1024) as disk:
        board = disk / "board.png"
        board.write_bytes(b"the board printed last week")
        fill(disk, leave_bytes=8 * 1024)  # the board is ~22 KB
        with pytest.raises(StorageError, match=f"cannot write {board}: No space left"):
            write_board_image(board)
        assert board.read_bytes() == b"the board printed last week"
        assert _temps(disk) == []


def test_a_full_disk_keeps_the_old_checkpoint(tmp_path: Path) -> None:
    torch = pytest.importorskip("torch")
    from enroll.errors import StorageError
    from enroll.train.run import save_checkpoint

    with small_disk(tmp_path, 1024) as disk:
        ckpt = disk / "pose_net.pt"
        save_checkpoint(ckpt, {"state_dict": {"w": torch.zeros(4)}, "epochs": 1})
        before = ckpt.read_bytes()
        fill(disk, leave_bytes=64 * 1024)
        with pytest.raises(StorageError, match=f"cannot write {ckpt}"):
            save_checkpoint(ckpt, {"state_dict": {"w": torch.zeros(100_000)}, "epochs": 2})
        assert ckpt.read_bytes() == before
        assert torch.load(ckpt, weights_only=False)["epochs"] == 1
        assert _temps(disk) == []
