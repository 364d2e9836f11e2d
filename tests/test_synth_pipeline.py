"""`enroll synthesize` end to end on a small mock-enrolled object: counts, split, exact labels,
determinism across workers, resume, verify, and the errors a user meets."""

from __future__ import annotations

import dataclasses
import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest

from enroll.cli import main
from enroll.devices.mock import demo_mesh
from enroll.errors import EnrollError, InvalidInputError
from enroll.geometry import R_from_quat
from enroll.shards import PoseShards, decode_pose, verify
from enroll.synth.backgrounds import NoBackgroundsError, RenderConfig, render_backgrounds
from enroll.synth.compositor import PoseConfig
from enroll.synth.inplane import project
from enroll.synth.labels import Symmetry, canonical_quat
from enroll.synth.run import SynthConfig, synthesize
from enroll.synth.source import NotAlignedError
from tests.synth_helpers import enrolled_root
from tests.test_synth_inplane import dist_to_mask

N, CROP = 80, 160  # 8 views x 10 rotations


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    src = enrolled_root(tmp_path_factory)
    root = tmp_path_factory.mktemp("synth")
    shutil.copytree(src, root, dirs_exist_ok=True)
    render_backgrounds(root, 3, config=RenderConfig(width=320, height=240, fx=307.5))
    return root


def _config(root: Path, out: Path, **kw) -> SynthConfig:
    base = dict(
        objects=("epsom_salts",), root=root, out=out, n=N, pose=PoseConfig(crop=CROP),
        shard_size=30, workers=1,
    )  # fmt: skip
    return SynthConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def shards(root: Path) -> Path:
    synthesize(_config(root, root / "out1"))
    return root / "out1" / "epsom_salts"


def _hashes(d: Path) -> dict[str, str]:
    return {s["file"]: s["sha256"] for s in json.loads((d / "manifest.json").read_text())["shards"]}


def test_counts_split_and_schema(shards: Path) -> None:
    m = json.loads((shards / "manifest.json").read_text())
    assert m["samples"] == {"train": 60, "val": 20}  # 2 of 8 views held out
    assert [s["file"] for s in m["shards"]] == ["train-00000.h5", "train-00001.h5", "val-00000.h5"]
    assert verify(shards).ok
    tr, va = PoseShards(shards, "train"), PoseShards(shards, "val")
    assert len(tr) == 60 and len(va) == 20
    views = lambda ds: {tuple(ds[i]["source"][:2]) for i in range(len(ds))}  # noqa: E731
    assert not views(tr) & views(va) and len(views(va)) == 2
    s = tr[37]
    assert s["rgb"].shape == (CROP, CROP, 3) and s["depth"].dtype == np.uint16
    assert s["quat"][0] >= 0 and abs(np.linalg.norm(s["quat"]) - 1) < 1e-6
    assert {int(tr[i]["source"][2]) for i in range(10)} == set(range(10))
    assert tr.attrs()["red_beta"] == pytest.approx(0.6)


def test_shard_labels_reproject_onto_the_shard_masks(shards: Path) -> None:
    pts = np.asarray(demo_mesh("epsom_salts").vertices)
    ds = PoseShards(shards, "train")
    n_checked = 0
    for i in range(len(ds)):
        s = ds[i]
        if s["occlusion"] > 0:
            continue  # occluded points are rightly off the visible mask
        uv = project(s["K"], pts @ s["R"].T.astype(np.float64) + s["t"])
        d = dist_to_mask(s["mask"] > 0, uv)
        inside = (uv >= 0).all(1) & (uv < CROP - 1).all(1)
        # background subtraction's mask and the calibrated pose, not the simulator's truth
        assert np.mean(d[inside] <= 0.5) > 0.97, (i, np.mean(d[inside] <= 0.5))
        assert np.percentile(d[inside], 99.5) < 3.0
        n_checked += 1
    assert n_checked >= 10


def test_xy_and_quat_decode_back_to_the_pose(shards: Path) -> None:
    ds = PoseShards(shards, "val")
    for i in range(0, len(ds), 3):
        s = ds[i]
        R, t = decode_pose(s["xy"], s["quat"], float(s["t"][2]), s["K"], CROP)
        assert np.allclose(t, s["t"], atol=1e-5)
        assert np.allclose(R, s["R"], atol=1e-5)  # no symmetry: the label is the pose
        assert abs(s["xy"]).max() < 8.5 / (CROP / 2) + 1e-6  # the jitter, no more


def _differences(a: Path, b: Path) -> list[str]:
    """Which shards and datasets differ between two folders (for a readable failure)."""
    import h5py

    out = []
    for f, h in _hashes(a).items():
        if _hashes(b).get(f) != h:
            with h5py.File(a / f) as fa, h5py.File(b / f) as fb:
                ga, gb = fa["pose"], fb["pose"]
                diff = [k for k in ga if not np.array_equal(ga[k][:], gb[k][:])]
                out.append(f"{f}: datasets {diff or 'equal (file bytes differ)'}")
    return out


def test_same_seed_same_bytes_on_any_number_of_workers(root: Path, shards: Path) -> None:
    synthesize(_config(root, root / "out2", workers=2))
    assert _hashes(root / "out2" / "epsom_salts") == _hashes(shards), _differences(
        shards, root / "out2" / "epsom_salts"
    )
    other = synthesize(_config(root, root / "out3", seed=1, shard_size=80))
    assert other[0].shards[0].sha256 not in _hashes(shards).values()


class _Heard:
    """A SynthProgress that records what it hears."""

    def __init__(self) -> None:
        self.made: dict[str, list[int]] = {}
        self.done: dict[str, int] = {}

    def started(self, name: str, samples: int, shards: int, skipped: int) -> None:
        self.total = samples

    def samples_done(self, name: str, shard: str, done: int) -> None:
        self.made.setdefault(shard, []).append(done)

    def shard_done(self, name: str, info) -> None:
        self.done[info.file] = info.samples


def test_sample_count_keeps_the_largest_report_per_shard_of_each_object() -> None:
    from enroll.synth.run import SampleCount

    c = SampleCount()
    assert c.update("a", "train-00000.h5", 25) == 25
    assert c.update("a", "train-00000.h5", 60) == 60  # its shard_done
    assert c.update("a", "train-00000.h5", 50) == 60  # a worker's report that came late
    assert c.update("a", "val-00000.h5", 20) == 80
    assert c.update("b", "train-00000.h5", 25) == 25  # another object's file of that name


@pytest.mark.parametrize("workers", [1, 2])
def test_progress_every_few_dozen_samples(root: Path, workers: int) -> None:
    from enroll.synth.shard_jobs import PROGRESS_EVERY

    heard = _Heard()
    synthesize(_config(root, root / f"progress{workers}", shard_size=60, workers=workers), heard)
    assert heard.done == {"train-00000.h5": 60, "val-00000.h5": 20}
    want = {f: list(range(PROGRESS_EVERY, n + 1, PROGRESS_EVERY)) for f, n in heard.done.items()}
    assert heard.made == {f: v for f, v in want.items() if v}, heard.made
    assert heard.made["train-00000.h5"]  # the bar moves within a shard


def test_split_by_sample(root: Path) -> None:
    synthesize(_config(root, root / "out4", split_by="sample"))
    tr = PoseShards(root / "out4" / "epsom_salts", "train")
    va = PoseShards(root / "out4" / "epsom_salts", "val")
    assert len(tr) == 64 and len(va) == 16
    vt = {tuple(tr[i]["source"][:2]) for i in range(len(tr))}
    vv = {tuple(va[i]["source"][:2]) for i in range(len(va))}
    assert vt & vv  # a random split shares source views


def test_interrupted_run_leaves_nothing_unverifiable_and_resume_finishes(
    root: Path, shards: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import enroll.synth.shard_jobs as shard_jobs

    out = root / "out5"
    real = shard_jobs.write_shard
    calls = []

    def dying(job, report=None, guard=None):
        calls.append(job.task.file)
        if len(calls) == 2:
            raise KeyboardInterrupt  # killed while writing the second shard
        return real(job, report, guard)

    monkeypatch.setattr(shard_jobs, "write_shard", dying)
    with pytest.raises(KeyboardInterrupt):
        synthesize(_config(root, out))
    monkeypatch.setattr(shard_jobs, "write_shard", real)
    d = out / "epsom_salts"
    assert not (d / "manifest.json").exists()
    # no temporary file left (the lock file stays: it is free once its holder is gone)
    assert sorted(p.name for p in d.iterdir()) == [".enroll.lock", "train-00000.h5"]
    with pytest.raises(EnrollError, match="--resume"):
        synthesize(_config(root, out))
    res = synthesize(_config(root, out, resume=True))
    assert res[0].written == 2 and verify(d).ok
    assert _hashes(d) == _hashes(shards)


def test_verify_names_a_truncated_or_altered_shard(root: Path, shards: Path) -> None:
    d = root / "out6"
    shutil.copytree(shards, d)
    with open(d / "train-00001.h5", "r+b") as f:
        f.seek(5000)
        f.write(b"\x00garbage")
    with open(d / "val-00000.h5", "r+b") as f:
        f.truncate(1000)
    rep = verify(d)
    assert not rep.ok and len(rep.problems) == 2
    assert "train-00001.h5" in rep.problems[0] and "altered" in rep.problems[0]
    assert "val-00000.h5" in rep.problems[1] and "truncated" in rep.problems[1]


def test_reader_is_a_picklable_map_style_dataset(shards: Path) -> None:
    ds = PoseShards(shards, "train", fields=("xy", "quat"))
    ds[0]
    again = pickle.loads(pickle.dumps(ds))  # what a spawned DataLoader worker receives
    assert np.array_equal(again[59]["xy"], ds[59]["xy"]) and set(again[0]) >= {"xy", "quat"}
    with pytest.raises(IndexError):
        ds[60]


def test_symmetric_object_gets_canonical_labels(root: Path, tmp_path: Path) -> None:
    from enroll.dataset import read_json, write_json

    r2 = tmp_path / "root"
    shutil.copytree(root, r2, ignore=shutil.ignore_patterns("out*"))
    f = r2 / "epsom_salts" / "alignment.json"
    a = read_json(f)
    a["symmetry"] = {"continuous": [{"axis": [0, 0, 1]}], "discrete": []}
    write_json(f, a)
    synthesize(_config(r2, r2 / "out", n=16, shard_size=16))
    ds = PoseShards(r2 / "out" / "epsom_salts", "train")
    sym = Symmetry.make([], [[0, 0, 1]])
    for i in range(len(ds)):
        s = ds[i]
        assert np.allclose(s["quat"], canonical_quat(s["R"].astype(np.float64), sym), atol=1e-5)
        # the label differs from the pose by a turn about the object's z only
        D = s["R"].T.astype(np.float64) @ R_from_quat(s["quat"])
        assert np.allclose(D[:, 2], [0, 0, 1], atol=1e-4)


def test_bad_input_names_the_step(root: Path, tmp_path: Path) -> None:
    with pytest.raises(InvalidInputError, match="multiple of 8"):
        synthesize(_config(root, tmp_path / "o", n=84))
    with pytest.raises(InvalidInputError, match="--crop 480 or less"):
        synthesize(_config(root, tmp_path / "o", pose=PoseConfig(crop=600)))
    with pytest.raises(InvalidInputError, match="background"):
        synthesize(_config(root, tmp_path / "o", pose=PoseConfig(crop=300)))
    bare = tmp_path / "bare"
    shutil.copytree(root / "epsom_salts", bare / "epsom_salts")
    with pytest.raises(NoBackgroundsError, match="enroll backgrounds render"):
        synthesize(_config(bare, tmp_path / "o"))
    (bare / "epsom_salts" / "alignment.json").unlink()
    with pytest.raises(NotAlignedError, match="enroll align"):
        synthesize(_config(bare, tmp_path / "o"))


def test_cli_synthesize_verify_and_errors(root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = root / "cli"
    argv = ["synthesize", "--object", "epsom_salts", "--root", str(root), "--out", str(out)]
    small = ["--n", "16", "--crop", "120", "--workers", "1"]
    assert main([*argv, *small]) == 0
    o, e = capsys.readouterr()
    assert "12 train + 4 val" in o
    assert main(["verify", str(out / "epsom_salts")]) == 0
    assert "2 shards, 16 samples verified" in capsys.readouterr().out
    (out / "epsom_salts" / "val-00000.h5").unlink()
    assert main(["verify", str(out / "epsom_salts")]) == 1
    e = capsys.readouterr().err
    assert "val-00000.h5: missing" in e and "Traceback" not in e
    assert main([*argv, *small, "--resume"]) == 0
    assert "(1 written)" in capsys.readouterr().out
    assert main([*argv, "--n", "15", "--crop", "120"]) == 1
    e = capsys.readouterr().err
    assert "multiple of 8" in e and "Traceback" not in e
    assert main(["synthesize", "--object", "nobody", "--root", str(root)]) == 1
    assert "enroll capture" in capsys.readouterr().err
    every = ["synthesize", "--all", "--root", str(root), "--out", str(root / "cli_all")]
    assert main([*every, *small]) == 0  # every aligned object: here the one
    assert "12 train + 4 val" in capsys.readouterr().out
    assert main(["synthesize", "--all", "--root", str(root / "cli_all")]) == 1
    assert "no aligned object" in capsys.readouterr().err


def test_pose_config_is_checked() -> None:
    with pytest.raises(InvalidInputError):
        PoseConfig(max_occlusion=1.0)
    with pytest.raises(InvalidInputError):
        dataclasses.replace(PoseConfig(), blend="soft")  # type: ignore[arg-type]


def test_segmentation_scenes_keep_exact_poses_and_the_scenes_labels(root: Path) -> None:
    from enroll.shards import SegScenes
    from enroll.synth.backgrounds import load_scene, scene_dirs

    res = synthesize(_config(root, root / "seg", n=0, scenes=6, shard_size=6))
    assert [r.kind for r in res] == ["seg"] and verify(res[0].path).ok
    m = json.loads((res[0].path / "manifest.json").read_text())
    assert m["classes"] == {"1": "epsom_salts", "2": "clutter", "3": "tote"}
    ds = SegScenes(res[0].path, "train")
    assert len(ds) == 5
    pts = np.asarray(demo_mesh("epsom_salts").vertices)
    bgs = {load_scene(p).color.tobytes(): load_scene(p) for p in scene_dirs(root)}
    checked = 0
    for i in range(len(ds)):
        s = ds[i]
        n = int(s["obj_count"])
        assert 1 <= n <= 4 and (s["obj_class"][:n] == 1).all()
        for j in range(n):
            inst = s["instance"] == j + 1
            assert np.all(s["label"][inst] == 1)
            if s["obj_visible"][j] < 0.999:
                continue  # partly under a later object
            uv = project(s["K"], pts @ s["obj_R"][j].T.astype(np.float64) + s["obj_t"][j])
            ok = (uv >= 0).all(1) & (uv[:, 0] < 319) & (uv[:, 1] < 239)
            d = dist_to_mask(inst, uv[ok])
            assert np.mean(d <= 0.5) > 0.97
            checked += 1
        # where nothing was pasted the scene's own labels stay (tote 3, clutter 2)
        free = (s["instance"] == 0) | (s["instance"] > 4)
        assert set(np.unique(s["label"][free])) <= {0, 2, 3}
        assert np.all(s["label"][s["instance"] > 4] == 2)
    assert checked >= 3
    assert bgs  # the scenes exist (their pixels under the objects are replaced)


@pytest.mark.parametrize("compression", ["gzip", "lzf", "none"])
def test_compressed_shards_read_back_the_same_samples(
    root: Path, shards: Path, compression: str
) -> None:
    out = root / f"c_{compression}"
    synthesize(_config(root, out, compression=compression))
    a, b = PoseShards(shards, "val"), PoseShards(out / "epsom_salts", "val")
    assert verify(out / "epsom_salts").ok
    for i in (0, 7, 19):
        for k in ("rgb", "depth", "mask", "quat"):
            assert np.array_equal(a[i][k], b[i][k])
