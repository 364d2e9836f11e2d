"""Bad input and interruptions as a user meets them: one line each, nothing marked complete that
is not, and nothing a later run leaves undone."""

from __future__ import annotations

import json
import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from enroll.calib import CalibConfig
from enroll.calib.calibrate import CalibView, calibrate_views
from enroll.calib.rigfile import CalibrationError, read_rig
from enroll.capture.capture import CaptureConfig, SequenceResult
from enroll.capture.session import run_capture
from enroll.cli import main
from enroll.dataset import ObjectDir
from enroll.devices.base import Intrinsics
from enroll.devices.select import RigOptions

SMALL = ["--backend", "mock", "--width", "160", "--height", "120"]


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def _one_line_error(code: int, out: str, err: str) -> str:
    assert code == 1, (out, err)
    assert "Traceback" not in out + err
    return err


@pytest.fixture(scope="module")
def calibrated_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A root with a rig.json from calibrating the simulated rig (640x480: the board needs it)."""
    root = tmp_path_factory.mktemp("calibrated")
    assert main(["calibrate", "--root", str(root), "--angles", "12", "--backend", "mock"]) == 0
    return root


def _copy_rig(src: Path, dst: Path, edit) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    data = json.loads((src / "rig.json").read_text())
    (dst / "rig.json").write_text(json.dumps(edit(data)))
    return dst


# ------------------------------------------------------------------ rig.json


@pytest.mark.parametrize(
    "name, change",
    [
        ("scaled", lambda T: T @ np.diag([1.01, 1.01, 1.01, 1.0])),
        ("mirrored", lambda T: T @ np.diag([1.0, 1.0, -1.0, 1.0])),
        (
            "sheared",
            lambda T: T @ np.array([[1, 0.02, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]),
        ),
        ("bad last row", lambda T: T + np.array([[0, 0, 0, 0]] * 3 + [[0, 0, 0.1, 0]])),
        ("not finite", lambda T: np.where(np.eye(4) > 0, np.nan, T)),
    ],
)
def test_a_non_rigid_T_cam_table_is_refused_when_read(
    calibrated_root: Path, tmp_path: Path, name: str, change
) -> None:
    def edit(d: dict) -> dict:
        d["T_cam_table"] = change(np.array(d["T_cam_table"])).tolist()
        return d

    root = _copy_rig(calibrated_root, tmp_path, edit)
    with pytest.raises(CalibrationError, match="not a rigid transform"):
        read_rig(root)


def test_capture_with_a_non_rigid_rig_json_marks_nothing_complete(
    calibrated_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    def scale(d: dict) -> dict:
        d["T_cam_table"] = (np.array(d["T_cam_table"]) @ np.diag([1.02, 1.02, 1.02, 1])).tolist()
        return d

    root = _copy_rig(calibrated_root, tmp_path, scale)
    err = _one_line_error(
        *_run(
            capsys,
            "capture",
            "--object",
            "epsom_salts",
            "--root",
            str(root),
            "--backend",
            "mock",
            "--sequences",
            "1",
            "--views",
            "2",
            "--yes",
        )
    )
    assert "rigid" in err and "enroll calibrate" in err
    assert ObjectDir(root, "epsom_salts").sequences() == []


def test_the_untouched_calibration_reads_back(calibrated_root: Path) -> None:
    # the guard above must not refuse what calibrate itself writes
    assert read_rig(calibrated_root) is not None


@pytest.mark.parametrize("content", ["[]", "{}", '{"T_cam_table": 3}', "not json"])
def test_info_does_not_call_a_broken_rig_json_calibrated(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], content: str
) -> None:
    (tmp_path / "rig.json").write_text(content)
    code, out, err = _run(capsys, "info", "--root", str(tmp_path))
    assert code == 0, err
    assert "unusable" in out and "enroll calibrate" in out


# ------------------------------------------------------------------ options


@pytest.mark.parametrize(
    "args, phrase",
    [
        (["--width", "0"], "--width and --height"),
        (["--height", "-5"], "--width and --height"),
        (["--servo-id", "300"], "--servo-id"),
        (["--gear-ratio", "0"], "--gear-ratio"),
        (["--depth-median", "0"], "--depth-median"),
        (["--baudrate", "0"], "--baudrate"),
        (["--camera-distance", "0.1"], "--camera-distance"),
        (["--camera-distance", "3"], "--camera-distance"),
    ],
)
def test_bad_rig_options_are_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], phrase: str
) -> None:
    err = _one_line_error(
        *_run(
            capsys,
            "capture",
            "--object",
            "epsom_salts",
            "--root",
            str(tmp_path),
            "--backend",
            "mock",
            *args,
            "--yes",
        )
    )
    assert phrase in err
    assert not (tmp_path / "epsom_salts").exists()


# ------------------------------------------------------------------ a read-only root


@pytest.fixture
def read_only_dir(tmp_path: Path) -> Iterator[Path]:
    """A folder nobody may write into: a read-only tmpfs when running as root (root ignores
    permission bits), else a folder without write permission."""
    d = tmp_path / "ro"
    d.mkdir()
    if os.geteuid() == 0:
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(d)])
        if r.returncode != 0:
            pytest.skip("running as root without permission to mount a read-only tmpfs")
        try:
            yield d
        finally:
            subprocess.run(["umount", str(d)], check=False)
    else:
        d.chmod(0o555)
        try:
            yield d
        finally:
            d.chmod(0o755)


@pytest.mark.parametrize("command", ["capture", "calibrate"])
def test_a_read_only_root_is_one_line_before_the_rig_moves(
    read_only_dir: Path, capsys: pytest.CaptureFixture[str], command: str
) -> None:
    args = [command, "--root", str(read_only_dir / "data"), *SMALL, "--yes"]
    if command == "capture":
        args += ["--object", "epsom_salts", "--views", "2"]
    err = _one_line_error(*_run(capsys, *args))
    assert "cannot write to" in err and str(read_only_dir) in err


# ------------------------------------------------------------------ interruption and resume


class _InterruptAt:
    """Progress that presses Ctrl-C as sequence `at` starts."""

    def __init__(self, at: int) -> None:
        self.at = at

    def sequence_started(self, index: int, views: int) -> None:
        if index == self.at:
            raise KeyboardInterrupt

    def view_done(self, index: int, view: int, angle_rad: float) -> None:
        pass

    def sequence_done(self, result: SequenceResult) -> None:
        pass


def test_resume_builds_the_cloud_of_a_sequence_finished_before_ctrl_c(
    calibrated_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = _copy_rig(calibrated_root, tmp_path, lambda d: d)
    opts = RigOptions(backend="mock")
    config = CaptureConfig(object="epsom_salts", root=root, sequences=2, views=3)
    with pytest.raises(KeyboardInterrupt):
        run_capture(opts, config, lambda message: None, _InterruptAt(1))
    obj = ObjectDir(root, "epsom_salts")
    resume = ["capture", "--object", "epsom_salts", "--root", str(root), "--backend", "mock"]
    resume += ["--sequences", "2", "--views", "3", "--resume", "--yes"]
    assert [s.index for s in obj.sequences()] == [0]
    assert not (obj.sequence(0).path / "cloud.ply").exists()  # Ctrl-C came before the clouds

    code, out, err = _run(capsys, *resume)
    assert code == 0, err
    for s in obj.sequences():
        assert (s.path / "cloud.ply").exists(), s.path
    assert "seq_000/cloud.ply" in out

    # every sequence complete, one cloud lost: --resume rebuilds it rather than "nothing to do"
    (obj.sequence(1).path / "cloud.ply").unlink()
    code, out, err = _run(capsys, *resume)
    assert code == 0, err
    assert (obj.sequence(1).path / "cloud.ply").exists() and "nothing to do" not in out


# ------------------------------------------------------------------ info after --sequences 1


def test_info_expects_the_sequences_that_were_asked_for(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = [
        "capture",
        "--object",
        "hand_weight",
        "--root",
        str(tmp_path),
        *SMALL,
        "--yes",
        "--views",
        "2",
    ]
    assert _run(capsys, *base, "--sequences", "1")[0] == 0
    _, out, _ = _run(capsys, "info", "--root", str(tmp_path))
    assert "sequence(s)" not in out  # one asked for, one captured: none missing

    # asking for more later raises the expectation
    assert _run(capsys, *base, "--sequences", "2", "--resume")[0] == 0
    (tmp_path / "hand_weight" / "seq_001").rename(tmp_path / "hand_weight" / "seq_001.partial")
    _, out, _ = _run(capsys, "info", "--root", str(tmp_path))
    assert "1 sequence(s): enroll capture --object hand_weight --resume" in out


# ------------------------------------------------------------------ calibration advice


def _blank_views(intr: Intrinsics, z_m: float, n: int = 12) -> list[CalibView]:
    grey = np.full((intr.height, intr.width, 3), 128, np.uint8)
    depth = np.full((intr.height, intr.width), z_m, np.float32)
    return [CalibView(grey, 2 * np.pi * i / n, 1, depth) for i in range(n)]


def test_calibration_advice_blames_resolution_when_markers_are_too_small() -> None:
    # 320x240 with the SR300-like lens, the plate 0.6 m away: a marker cell is ~1.5 px
    intr = Intrinsics(320, 240, 290.0, 290.0, 159.5, 119.5)
    with pytest.raises(CalibrationError) as e:
        calibrate_views(
            _blank_views(intr, 0.6), intr, {"backend": "test"}, CalibConfig(n_angles=12)
        )
    msg = str(e.value)
    assert "higher resolution" in msg and "320x240" in msg and "light" not in msg


def test_calibration_advice_blames_lighting_when_markers_are_big_enough() -> None:
    intr = Intrinsics(640, 480, 580.0, 580.0, 319.5, 239.5)  # a cell is ~3.9 px at 0.55 m
    with pytest.raises(CalibrationError) as e:
        calibrate_views(
            _blank_views(intr, 0.55), intr, {"backend": "test"}, CalibConfig(n_angles=12)
        )
    msg = str(e.value)
    assert "light it evenly" in msg and "resolution" not in msg


# ------------------------------------------------------------------ synthesize


@pytest.fixture(scope="module")
def synth_ready(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tests.synth_helpers import synth_root

    return synth_root(tmp_path_factory, "bad_synth")


def _synthesize(root: Path, out: Path, *args: str) -> list[str]:
    base = ["synthesize", "--object", "epsom_salts", "--root", str(root), "--out", str(out)]
    return [*base, "--crop", "96", "--workers", "1", *args]


@pytest.mark.parametrize(
    "args, phrase",
    [
        (["--seed", "-1"], "--seed -1: use a whole number from 0 to"),
        (["--seed", str(2**70)], f"--seed {2**70}: use a whole number from 0 to"),
        (["--jitter", "nan"], "--jitter nan: give a finite number"),
        (["--workers", "-1"], "--workers -1: give 0 (one per core)"),
        (["--n", "0"], "--n 0 and no --scenes: nothing to synthesize"),
        (["--n", "-8"], "--n -8: give 0 or more"),
        (["--n", str(10**9)], "would take at least"),  # ~70 TB at crop 96
    ],
)
def test_bad_synthesize_options_are_one_line_and_write_nothing(
    synth_ready: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], args, phrase: str
) -> None:
    out = tmp_path / "shards"
    err = _one_line_error(*_run(capsys, *_synthesize(synth_ready, out, *args)))
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1 and phrase in lines[0], err
    assert not out.exists()


def test_n_beyond_the_disk_names_the_size_and_the_free_space(
    synth_ready: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tests.disks import small_disk

    with small_disk(tmp_path, 4096) as disk:  # 4 MB: 800 samples at crop 96 need 23 MB
        err = _one_line_error(*_run(capsys, *_synthesize(synth_ready, disk, "--n", "800")))
        assert "would take at least 18.8 MB" in err and "4.2 MB is free" in err, err
        assert list(disk.iterdir()) == []
        # what fits is not refused: 16 samples, ~0.2 MB
        assert _run(capsys, *_synthesize(synth_ready, disk, "--n", "16"))[0] == 0


def test_resume_into_a_read_only_output_folder_is_one_line(
    synth_ready: Path, read_only_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = read_only_dir / "shards"
    err = _one_line_error(*_run(capsys, *_synthesize(synth_ready, out, "--n", "16", "--resume")))
    assert "cannot write to" in err and str(out) in err, err
