"""Kills and races of real `enroll synthesize` runs: the figures of issue 17.

    .venv/bin/python benchmarks/bench_integrity.py [--root DIR] [--kills 10] [--races 10]

On the benchmark's object (bench_synth.py builds it into --root): one clean run (2 workers),
then

- kills: a run SIGKILLed at a random moment of its length (the parent only, as the OOM killer
  or `kill -9` does); 5 s later, which of its workers are still alive; then `--resume`, and
  whether its shards are byte-identical to the clean run's and verify passes;
- races: two runs into one folder, the second started 0-3 s after the first (and with
  `--resume`, as a user who thinks the first one died would); which ones finished and what the
  refused one printed; then whether every shard of the folder under its final name is the
  clean run's bytes, and whether verify passes.
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

OPTS = ["--n", "240", "--crop", "128", "--shard-size", "40", "--workers", "2"]


def enroll(*args: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "COLUMNS": "200"}
    return subprocess.Popen(
        [sys.executable, "-m", "enroll", *args], cwd=ROOT, env=env, text=True,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
    )  # fmt: skip


def synth(root: Path, out: Path, *more: str) -> subprocess.Popen:
    return enroll("synthesize", "--object", "epsom_salts", "--root", str(root), "--out", str(out),
                  *OPTS, *more)  # fmt: skip


def children(pid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if int((p / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(p.name))
            except (OSError, ValueError):
                pass
    return out


def alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def shard_hashes(d: Path) -> dict[str, str]:
    from enroll.synth.writer import sha256_file

    return {p.name: sha256_file(p) for p in sorted(d.glob("*.h5"))}


def ok(d: Path) -> bool:
    from enroll.errors import EnrollError
    from enroll.shards import verify

    try:
        return verify(d).ok
    except EnrollError:
        return False


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", type=Path, default=Path("/tmp/enroll_bench_synth"))
    ap.add_argument("--kills", type=int, default=10)
    ap.add_argument("--races", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    from benchmarks.bench_synth import build

    build(a.root)
    rnd = random.Random(a.seed)
    work = a.root / "integrity"
    shutil.rmtree(work, ignore_errors=True)
    t = time.perf_counter()
    p = synth(a.root, work / "clean")
    _, e = p.communicate()
    assert p.returncode == 0, e
    length = time.perf_counter() - t
    clean = shard_hashes(work / "clean" / "epsom_salts")
    print(f"clean run: {length:.1f} s, {len(clean)} shards")

    left_total = 0
    for k in range(a.kills):
        out = work / f"kill{k}"
        d = out / "epsom_salts"
        at = rnd.uniform(0.1, 1.0) * length
        p = synth(a.root, out)
        time.sleep(at)
        kids = children(p.pid)
        p.kill()
        p.communicate()
        time.sleep(5)
        left = [c for c in kids if alive(c)]
        left_total += len(left)
        done_before = len(list(d.glob("*.h5"))) if d.exists() else 0
        r = synth(a.root, out, "--resume")
        _, e = r.communicate()
        same = r.returncode == 0 and shard_hashes(d) == clean and ok(d)
        print(f"kill {k}: at {at:5.1f} s, {len(kids)} children, {len(left)} alive 5 s later, "
              f"{done_before} shards done; --resume: exit {r.returncode}, "
              f"{'byte-identical, verified' if same else 'DIFFERENT: ' + e.strip()[-200:]}")  # fmt: skip

    bad_total = 0
    for k in range(a.races):
        out = work / f"race{k}"
        d = out / "epsom_salts"
        first = synth(a.root, out)
        time.sleep(rnd.uniform(0.0, 3.0))
        second = synth(a.root, out, "--resume")
        (_, e1), (_, e2) = first.communicate(), second.communicate()
        have = shard_hashes(d) if d.exists() else {}
        differ = [f for f, h in have.items() if clean.get(f) != h]
        bad_total += len(differ)
        said = [x for x in (e1 + e2).splitlines() if x.startswith("error:")]
        print(f"race {k}: exits {first.returncode}/{second.returncode}, verify "
              f"{'passes' if ok(d) else 'fails'}, {len(have)} shards, {len(differ)} differ from "
              f"the clean run; {said[0][:110] if said else ''}")  # fmt: skip
    print(
        f"workers alive 5 s after a kill: {left_total}; shards differing after races: {bad_total}"
    )
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
