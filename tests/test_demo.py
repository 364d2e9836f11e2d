"""`enroll demo` end to end, small: one object, 2 sequences x 4 views, 16 samples. Checks every
stage's output on disk, the progress protocol, and that a second run reuses what is there."""

from __future__ import annotations

import json
import shutil

import pytest

from enroll.cli import main
from enroll.demo import DemoConfig, run_demo
from enroll.errors import InvalidInputError
from enroll.shards import PoseShards, verify
from tests.synth_helpers import enrolled_root


class Recorder:
    def __init__(self) -> None:
        self.events: list[tuple] = []

    def stage_started(self, stage, total):
        self.events.append(("start", stage, total))

    def stage_advanced(self, stage, done, total):
        self.events.append(("advance", stage, done, total))

    def stage_done(self, stage, seconds, note):
        self.events.append(("done", stage, note))


SMALL = dict(
    objects=("hand_weight",), sequences=2, views=4, n=16, scenes=2, backgrounds=2, workers=1
)


@pytest.mark.slow
def test_small_demo_runs_every_stage_and_reuses_them(tmp_path, tmp_path_factory):
    root = tmp_path / "d"
    root.mkdir()
    # the session's calibrated rig (calibration has its own tests; it is the slowest stage)
    shutil.copy(enrolled_root(tmp_path_factory) / "rig.json", root / "rig.json")
    rec = Recorder()
    r = run_demo(DemoConfig(root=root, **SMALL), rec)

    assert r.rig == root / "rig.json"
    obj = root / "hand_weight"
    assert sorted(p.name for p in obj.glob("seq_*")) == ["seq_000", "seq_001"]
    align = json.loads((obj / "alignment.json").read_text())
    assert set(align["sequences"]) == {"seq_000", "seq_001"}
    assert (obj / "model.ply").exists()
    assert json.loads((obj / "mesh.json").read_text())["closed"]
    assert len(list((root / "backgrounds").glob("scene_*"))) == 2
    shards = r.shards["hand_weight"]
    assert verify(shards).ok
    ds = PoseShards(shards, "train")
    assert len(ds) + len(PoseShards(shards, "val")) == 16
    assert r.scenes is not None and verify(r.scenes).ok
    assert r.report is not None and r.report.exists()

    notes = {e[1]: e[2] for e in rec.events if e[0] == "done"}
    assert notes["calibrate"] == "rig.json kept"
    assert notes["capture hand_weight"] == "2 sequences × 4 views"
    started = [e[1] for e in rec.events if e[0] == "start"]
    done = [e[1] for e in rec.events if e[0] == "done"]
    assert started == done  # every stage that starts, ends, in order
    assert started == [
        "calibrate",
        "capture hand_weight",
        "align hand_weight",
        "mesh hand_weight",
        "backgrounds",
        "synthesize hand_weight",
        "scenes",
        "report",
    ]
    views = [e for e in rec.events if e[0] == "advance" and e[1] == "capture hand_weight"]
    assert [e[2] for e in views] == list(range(1, 9)) and all(e[3] == 8 for e in views)
    made = [e[2:] for e in rec.events if e[0] == "advance" and e[1] == "synthesize hand_weight"]
    assert made[-1] == (16, 16) and all(a[0] <= b[0] for a, b in zip(made, made[1:]))

    # again: nothing captured or rendered twice, the same shards kept
    rec2 = Recorder()
    r2 = run_demo(DemoConfig(root=root, **SMALL), rec2)
    notes = {e[1]: e[2] for e in rec2.events if e[0] == "done"}
    assert notes["calibrate"] == "rig.json kept"
    assert notes["capture hand_weight"] == "2 sequences kept"
    assert notes["align hand_weight"] == "alignment.json kept"
    assert notes["mesh hand_weight"] == "mesh.ply kept"
    assert notes["backgrounds"] == "2 scenes kept"
    assert "(0 of" in notes["synthesize hand_weight"]  # no shard written again
    assert r2.shards == r.shards


def test_demo_refuses_bad_options_in_one_line(tmp_path, capsys):
    with pytest.raises(InvalidInputError, match="multiple of 8"):
        DemoConfig(root=tmp_path, sequences=2, views=4, n=20)
    with pytest.raises(InvalidInputError, match="not a demo object"):
        run_demo(DemoConfig(root=tmp_path, objects=("teapot",)))
    assert main(["demo", "--root", str(tmp_path), "--objects", "teapot"]) == 1
    err = capsys.readouterr().err
    assert "teapot is not a demo object" in err and "Traceback" not in err
