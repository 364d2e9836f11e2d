"""The small simulated captures the alignment tests share (made once per session), and a
check that they are what the tests assume."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rigs import capture_small

from enroll.clouds import write_object_clouds
from enroll.dataset import ObjectDir

_CACHE: dict[str, ObjectDir] = {}


def small_capture(factory: pytest.TempPathFactory, name: str, sequences: int = 3) -> ObjectDir:
    """`sequences` sequences of 8 views at 320x240 of demo object `name`, with the simulator's
    T_cam_table (a ChArUco fit needs more pixels than 320x240 give); cached per session."""
    key = f"{name}-{sequences}"
    if key not in _CACHE:
        obj, _, _ = capture_small(factory.mktemp(f"align-{name}"), name, sequences, seed=2)
        write_object_clouds(obj)
        _CACHE[key] = obj
    return _CACHE[key]


@pytest.fixture(scope="session")
def epsom(tmp_path_factory: pytest.TempPathFactory) -> ObjectDir:
    return small_capture(tmp_path_factory, "utility_brush")


def test_small_capture_has_clouds_and_truth(epsom: ObjectDir) -> None:
    seqs = epsom.sequences()
    assert len(seqs) == 3
    for s in seqs:
        assert (s.path / "cloud.ply").exists()
        gt = s.load_ground_truth()
        assert gt is not None and len(gt["views"]) == 8
        assert np.asarray(gt["T_cam_table"]).shape == (4, 4)
    assert isinstance(epsom.path, Path)
