"""`enroll calibrate` as one library call: build and connect the rig, calibrate, write rig.json."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from enroll.calib.calibrate import CalibConfig, Progress, calibrate
from enroll.calib.rigfile import RigCalibration, write_rig
from enroll.dataset import ensure_writable
from enroll.devices.select import RigOptions, make_rig
from enroll.fileio import writer_lock


@dataclass(frozen=True)
class CalibrationRun:
    calibration: RigCalibration
    path: Path


def run_calibration(
    opts: RigOptions,
    root: Path,
    ask: Callable[[str], None],
    config: CalibConfig = CalibConfig(),
    progress: Progress | None = None,
) -> CalibrationRun:
    """Calibrate the rig `opts` describes and write `<root>/rig.json`. A fit that fails the
    quality bars raises CalibrationError and writes nothing."""
    ensure_writable(root)  # before the plate turns, not after the fit
    with writer_lock(root, "enroll calibrate"):  # one rig.json writer
        with make_rig(opts, ask) as rig:
            calib = calibrate(rig, config, progress)
        return CalibrationRun(calib, write_rig(root, calib))
