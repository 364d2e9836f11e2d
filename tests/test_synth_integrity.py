"""What a real lab does to `enroll synthesize` and its shards: two runs into one folder, SIGKILL,
Ctrl-C, a full disk, edited shards and manifests. Each run is a real `enroll` process where the
case needs one (locks and signals belong to processes)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from enroll.cli import main
from enroll.errors import StorageError
from enroll.shards import PoseShards, read_manifest, verify
from enroll.synth.compositor import PoseConfig
from enroll.synth.run import SynthConfig, synthesize
from enroll.synth.writer import SCHEMA_VERSION
from tests.disks import fill, small_disk
from tests.synth_helpers import synth_root

REPO = Path(__file__).resolve().parents[1]
N, CROP, SHARD = 32, 96, 8  # 8 views x 4 rotations: 3 train + 1 val shards
OPTS = ["--n", str(N), "--crop", str(CROP), "--shard-size", str(SHARD)]


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    return synth_root(tmp_path_factory, "integrity")


def _config(root: Path, out: Path, **kw) -> SynthConfig:
    base = dict(
        objects=("epsom_salts",), root=root, out=out, n=N, pose=PoseConfig(crop=CROP),
        shard_size=SHARD, workers=1,
    )  # fmt: skip
    return SynthConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def clean(root: Path) -> Path:
    """An uninterrupted run's folder: what every other run must reproduce byte for byte."""
    synthesize(_config(root, root / "clean"))
    return root / "clean" / "epsom_salts"


def _hashes(d: Path) -> dict[str, str]:
    return {s["file"]: s["sha256"] for s in json.loads((d / "manifest.json").read_text())["shards"]}


def _files(d: Path) -> list[str]:
    return sorted(p.name for p in d.iterdir() if p.name != ".enroll.lock")


def _enroll(*args: str) -> subprocess.Popen:
    """`enroll ARGS` as its own process (this tree's code), output captured, leading its own
    process group as a command started from a shell does (Ctrl-C signals the whole group)."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "COLUMNS": "200"}
    return subprocess.Popen(
        [sys.executable, "-m", "enroll", *args], cwd=REPO, env=env, text=True,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
    )  # fmt: skip


def _synth_args(root: Path, out: Path, *more: str) -> list[str]:
    base = ["synthesize", "--object", "epsom_salts", "--root", str(root), "--out", str(out)]
    return [*base, *OPTS, *more]


def _children(pid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                stat = (p / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(p.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"  # a zombie has stopped; only its exit status is left to collect


def _wait_for(what, timeout: float = 120.0, every: float = 0.02):
    t = time.monotonic()
    while time.monotonic() - t < timeout:
        v = what()
        if v:
            return v
        time.sleep(every)
    raise AssertionError(f"timed out waiting for {what}")


def _holds_lock(d: Path, pid: int) -> bool:
    try:
        return json.loads((d / ".enroll.lock").read_text())["pid"] == pid
    except (OSError, ValueError, KeyError):
        return False


# ------------------------------------------------------------------ one writer per folder


def test_a_second_run_into_the_folder_is_refused_and_the_first_one_is_untouched(
    root: Path, clean: Path
) -> None:
    out = root / "twice"
    d = out / "epsom_salts"
    first = _enroll(*_synth_args(root, out, "--workers", "1"))
    try:
        _wait_for(lambda: _holds_lock(d, first.pid))
        os.kill(
            first.pid, signal.SIGSTOP
        )  # the first run holds the lock mid-run, as long as needed
        second = _enroll(*_synth_args(root, out, "--workers", "1", "--resume", "--seed", "1"))
        o, e = second.communicate(timeout=120)
        assert second.returncode == 1, (o, e)
        assert "Traceback" not in e and len(e.strip().splitlines()) == 1, e
        assert f"in use by another enroll synthesize (pid {first.pid}" in e
    finally:
        os.kill(first.pid, signal.SIGCONT)
    o, e = first.communicate(timeout=300)
    assert first.returncode == 0, e
    assert verify(d).ok and _hashes(d) == _hashes(clean)
    assert _files(d) == _files(clean)  # nothing of the second run's left


def test_the_lock_is_taken_before_anything_in_the_folder_is_touched(root: Path) -> None:
    from enroll.fileio import writer_lock

    out = root / "held"
    d = out / "epsom_salts"
    d.mkdir(parents=True)
    leftover = d / ".enroll-tmp-train-00000.h5.abc.h5"  # another writer's file in progress
    leftover.write_bytes(b"x")
    with writer_lock(d, "enroll synthesize"):
        r = _enroll(*_synth_args(root, out, "--workers", "1", "--overwrite"))
        o, e = r.communicate(timeout=120)
    assert r.returncode == 1 and "in use by another enroll synthesize" in e, e
    assert leftover.exists()  # not removed by the refused run


# ------------------------------------------------------------------ SIGKILL and Ctrl-C


def test_a_killed_run_leaves_no_worker_and_no_stale_lock(root: Path, clean: Path) -> None:
    out = root / "killed"
    d = out / "epsom_salts"
    run = _enroll(*_synth_args(root, out, "--workers", "2"))
    try:
        _wait_for(lambda: _holds_lock(d, run.pid))
        # a shard being written and both workers up (two temporary files at once is a window
        # a fast machine can miss: a shard of 8 samples takes a fraction of a second)
        _wait_for(
            lambda: list(d.glob(".enroll-tmp-*")) and len(_children(run.pid)) >= 2, every=0.005
        )
        workers = _children(run.pid)
        assert len(workers) >= 2
    finally:
        run.kill()
        run.communicate()
    t = time.monotonic()
    while any(_alive(p) for p in workers) and time.monotonic() - t < 5:
        time.sleep(0.05)
    assert not [p for p in workers if _alive(p)], "workers outlived their parent"
    assert not (d / "manifest.json").exists()
    again = _enroll(*_synth_args(root, out, "--workers", "2", "--resume"))
    o, e = again.communicate(timeout=300)
    assert again.returncode == 0, e  # the dead run's lock died with it
    assert verify(d).ok and _hashes(d) == _hashes(clean)
    assert _files(d) == _files(clean)  # its temporary files removed


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_process_that_asked_to_die_with_its_parent_does(tmp_path: Path) -> None:
    # a parent starts a child that calls die_with_parent() and then sleeps; the parent dies
    code = (
        "import os, subprocess, sys, time\n"
        "c = subprocess.Popen([sys.executable, '-c', 'import sys; from enroll.synth.workers import "
        'die_with_parent as d; d(); open(sys.argv[1], "w").close(); import time; time.sleep(60)\', '
        f"{str(tmp_path / 'ready')!r}], stdout=subprocess.DEVNULL)\n"
        "print(c.pid, flush=True)\n"
        f"while not os.path.exists({str(tmp_path / 'ready')!r}) and c.poll() is None:\n"
        "    time.sleep(0.01)\n"
        "os._exit(0)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    r = subprocess.run(
        [sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, text=True, timeout=120
    )
    child = int(r.stdout.split()[0])
    assert (tmp_path / "ready").exists()  # it ran, asked, and was waiting
    t = time.monotonic()
    while _alive(child) and time.monotonic() - t < 5:
        time.sleep(0.02)
    assert not _alive(child)


def test_no_shard_is_renamed_in_once_the_guard_says_stop(tmp_path: Path) -> None:
    from enroll.synth.writer import ShardWriter

    fields = {"x": ((2,), "<f4")}
    calls = []

    def guard() -> None:  # quiet for the rows, then the parent is gone before the rename
        calls.append(1)
        if len(calls) > 3:
            raise KeyboardInterrupt

    w = ShardWriter(tmp_path / "a.h5", "train", "pose", fields, 3, "none", {}, guard)
    for i in range(3):
        w.add({"x": np.full(2, i, np.float32)})
    with pytest.raises(KeyboardInterrupt):
        w.close()
    assert len(calls) == 4 and list(tmp_path.iterdir()) == []


def test_a_worker_whose_parent_changed_writes_nothing(tmp_path: Path, monkeypatch) -> None:
    import enroll.synth.workers as workers

    monkeypatch.setattr(workers, "_PARENT", os.getppid() + 1)
    with pytest.raises(workers._Orphaned):
        workers._guard()
    monkeypatch.setattr(workers, "_PARENT", os.getppid())
    workers._guard()  # the right parent: nothing raised


def test_ctrl_c_stops_the_queued_shards_at_once(root: Path) -> None:
    out = root / "ctrl_c"
    d = out / "epsom_salts"

    class Interrupt:
        def started(self, name, samples, shards, skipped) -> None:
            pass

        def shard_done(self, name, info) -> None:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):  # 8 shards of 4 on 2 workers
        synthesize(_config(root, out, shard_size=4, workers=2), Interrupt())
    # the first shard done, perhaps the other worker's that finished with it; none of the
    # 3 queued or the 2 running ones finished afterwards (their files removed)
    assert 1 <= len(list(d.glob("*.h5"))) <= 2, _files(d)
    assert not list(d.glob(".enroll-tmp-*")) and not (d / "manifest.json").exists()


def test_ctrl_c_while_the_workers_start_is_one_line(root: Path) -> None:
    out = root / "ctrl_c_start"
    run = _enroll(*_synth_args(root, out, "--workers", "2"))
    try:
        _wait_for(lambda: _children(run.pid), every=0.005)  # the workers are being spawned
        time.sleep(0.2)  # they import numpy, h5py, cv2...
        os.killpg(run.pid, signal.SIGINT)  # Ctrl-C: the run and its workers
        o, e = run.communicate(timeout=60)
    finally:
        run.kill()
    assert run.returncode == 130, e
    lines = [x for x in e.splitlines() if x.strip() and not x.startswith("epsom_salts ")]
    assert lines == ["interrupted: nothing half-written is marked complete; --resume carries on"], e


# ------------------------------------------------------------------ a full disk


@pytest.mark.parametrize("workers", [1, 2])
def test_a_full_disk_is_one_line_and_keeps_the_last_good_state(
    root: Path, clean: Path, tmp_path: Path, workers: int
) -> None:
    with small_disk(tmp_path, 64 * 1024) as disk:
        d = disk / "epsom_salts"

        class FillAfterFirst:  # the disk fills up while the second shard is written
            def started(self, name, samples, shards, skipped) -> None:
                pass

            def shard_done(self, name, info) -> None:
                if not (disk / ".filler").exists():
                    fill(disk)

        with pytest.raises(StorageError) as e:
            synthesize(_config(root, disk, workers=workers), FillAfterFirst())
        msg = str(e.value)
        assert "No space left on device" in msg and "\n" not in msg, msg
        assert ".enroll-tmp" not in msg  # it names the shard, not its temporary file
        names = _files(d)
        assert "manifest.json" not in names and not [n for n in names if n.startswith(".")]
        for n in names:  # every shard under its final name is the clean run's
            assert _sha(d / n) == _hashes(clean)[n], n
        (disk / ".filler").unlink()
        res = synthesize(_config(root, disk, workers=workers, resume=True))
        assert res[0].written == 4 - len(names)
        assert verify(d).ok and _hashes(d) == _hashes(clean)


def test_a_full_disk_through_the_cli_is_one_line(
    root: Path, tmp_path: Path, capsys, monkeypatch
) -> None:
    import enroll.synth.shard_jobs as shard_jobs

    with small_disk(tmp_path, 64 * 1024) as disk:
        real = shard_jobs.write_shard

        def filling(job, report=None, guard=None):
            if job.task.number == 1:
                fill(disk)
            return real(job, report, guard)

        monkeypatch.setattr(shard_jobs, "write_shard", filling)
        code = main(_synth_args(root, disk, "--workers", "1"))
        o, e = capsys.readouterr()
        assert code == 1 and "Traceback" not in e
        assert "No space left on device" in e and "train-00001.h5" in e, e
        assert not (disk / "epsom_salts" / "manifest.json").exists()


def _sha(p: Path) -> str:
    from enroll.synth.writer import sha256_file

    return sha256_file(p)


# ------------------------------------------------------------------ --resume


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_resume_rewrites_a_shard_whose_bytes_differ_from_the_manifest(
    root: Path, clean: Path
) -> None:
    out = root / "altered"
    d = _copy(clean, out / "epsom_salts")
    with h5py.File(d / "train-00001.h5", "r") as f:  # a byte of a sample's pixels
        at = f["pose"]["rgb"].id.get_chunk_info(3).byte_offset + 200
    with open(d / "train-00001.h5", "r+b") as f:
        f.seek(at)
        b = f.read(1)
        f.seek(at)
        f.write(bytes([b[0] ^ 0x10]))
    assert not verify(d).ok
    res = synthesize(_config(root, out, resume=True))
    assert res[0].written == 1  # the altered one, and only it
    assert verify(d).ok and _hashes(d) == _hashes(clean)


def test_resume_without_a_manifest_keeps_only_shards_that_read_back_whole(
    root: Path, clean: Path
) -> None:
    out = root / "no_manifest"
    d = _copy(clean, out / "epsom_salts")
    (d / "manifest.json").unlink()  # an interrupted run's folder
    with h5py.File(d / "val-00000.h5", "r") as f:  # a sample's compressed block: garbage
        at = f["pose"]["depth"].id.get_chunk_info(2).byte_offset
    with open(d / "val-00000.h5", "r+b") as f:
        f.seek(at)
        f.write(b"\xff" * 16)
    res = synthesize(_config(root, out, resume=True))
    assert res[0].written == 1
    assert verify(d).ok and _hashes(d) == _hashes(clean)


# ------------------------------------------------------------------ verify and the manifest


def _edit_manifest(d: Path, edit) -> None:
    m = json.loads((d / "manifest.json").read_text())
    edit(m)
    (d / "manifest.json").write_text(json.dumps(m))


@pytest.mark.parametrize(
    "field, edit",
    [
        ("seed", lambda m: m.update(seed=7)),
        ("classes", lambda m: m.update(classes={"1": "hand_weight"})),
        ("compression", lambda m: m.update(compression="gzip")),
        ("crop_size", lambda m: m.update(crop_size=CROP + 1)),  # also the shapes
        ("plan_digest", lambda m: m.update(plan_digest="0" * 16)),
        ("encoding.red_beta", lambda m: m["encoding"].update(red_beta=0.5)),
        ("pose_config.jitter_px", lambda m: m["pose_config"].update(jitter_px=2.0)),
        ("symmetry", lambda m: m.update(symmetry={"epsom_salts": {"discrete": [[0, 0, 1, 2]]}})),
    ],
)
def test_verify_holds_the_manifest_to_the_shards_attributes(
    root: Path, clean: Path, tmp_path: Path, field: str, edit
) -> None:
    d = _copy(clean, tmp_path / "m")
    _edit_manifest(d, edit)
    rep = verify(d)
    assert not rep.ok
    assert any(field in p or field.split(".")[0] in p for p in rep.problems), rep.problems


def test_verify_refuses_a_shard_named_by_a_path(clean: Path, tmp_path: Path) -> None:
    import shutil

    d = _copy(clean, tmp_path / "m")
    elsewhere = tmp_path / "elsewhere.h5"
    shutil.copy(d / "val-00000.h5", elsewhere)  # the same bytes: size and sha256 would pass
    (d / "val-00000.h5").unlink()
    for name in (str(elsewhere), "../elsewhere.h5"):
        _edit_manifest(d, lambda m: m["shards"][-1].update(file=name))
        with pytest.raises(StorageError, match="a file in the folder itself"):
            verify(d)
        with pytest.raises(StorageError, match="a file in the folder itself"):
            PoseShards(d, "val")


@pytest.mark.parametrize(
    "edit, phrase",
    [
        (lambda m: m.pop("shards"), "no list of shards"),
        (lambda m: m.update(crop_size="big"), "crop_size"),
        (lambda m: m.update(crop_size=0), "crop_size"),
        (lambda m: m.update(kind="depth"), "kind"),
        (lambda m: m["shards"].append(None), "null, not a shard entry"),
        (lambda m: m["shards"][0].pop("sha256"), "sha256"),
    ],
)
def test_a_broken_manifest_is_one_line_for_verify_and_resume(
    root: Path, clean: Path, capsys, edit, phrase: str
) -> None:
    import shutil

    out = root / "broken"
    shutil.rmtree(out, ignore_errors=True)
    d = _copy(clean, out / "epsom_salts")
    _edit_manifest(d, edit)
    for argv in (["verify", str(d)], _synth_args(root, out, "--workers", "1", "--resume")):
        code = main(argv)
        o, e = capsys.readouterr()
        assert code == 1 and "Traceback" not in o + e, e
        assert phrase in e and "manifest.json" in e, e
    assert _hashes(clean) == {  # --resume touched none of the shards
        f: _sha(d / f) for f in _hashes(clean)
    }


def test_the_reader_refuses_a_schema_version_it_does_not_know(clean: Path, tmp_path: Path) -> None:
    d = _copy(clean, tmp_path / "m")
    assert len(PoseShards(d, "train")) == 24
    new, old = SCHEMA_VERSION + 1, SCHEMA_VERSION - 1
    for v in (new, old):  # a newer writer's, and the one before /seg had obj_px_all
        _edit_manifest(d, lambda m: m.update(schema_version=v))
        with pytest.raises(
            StorageError, match=f"schema version {v}, this reader knows {SCHEMA_VERSION}"
        ):
            PoseShards(d, "train")
    _edit_manifest(d, lambda m: m.update(schema_version=SCHEMA_VERSION))
    with h5py.File(d / "train-00001.h5", "r+") as f:  # one shard of a newer writer
        f["pose"].attrs["schema_version"] = new
    ds = PoseShards(d, "train")
    ds[0]  # shard 0 is of this version
    with pytest.raises(StorageError, match=f"train-00001.h5: schema version {new}"):
        ds[SHARD]


def test_read_manifest_accepts_what_synthesize_writes(clean: Path) -> None:
    m = read_manifest(clean)
    assert [s["file"] for s in m["shards"]] == list(_hashes(clean))
