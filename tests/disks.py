"""A real full disk for tests: a small tmpfs mounted for the test, so that open3d, h5py, OpenCV
and Python all meet the kernel's own ENOSPC (no monkeypatched `open` that only Python would see).

Mounting needs root (CI and the developers' machines run as root); elsewhere the tests that use
it skip, and under CI they fail instead.
"""

from __future__ import annotations

import os
import subprocess
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest


@contextmanager
def small_disk(tmp_path: Path, size_kb: int) -> Iterator[Path]:
    """A folder on a fresh tmpfs of `size_kb` KiB; unmounted afterwards."""
    mnt = tmp_path / f"disk-{uuid.uuid4().hex[:8]}"
    mnt.mkdir()
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs", str(mnt)],
        capture_output=True,
        text=True,
    )
    if r.returncode != 0:
        msg = f"cannot mount a tmpfs for a full-disk test: {r.stderr.strip()}"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def fill(folder: Path, leave_bytes: int = 0) -> None:
    """Fill the file system under `folder` until at most `leave_bytes` are free."""
    st = os.statvfs(folder)
    free = st.f_bavail * st.f_frsize - leave_bytes
    with open(folder / ".filler", "wb") as f:
        while free > 0:
            n = min(free, 1 << 20)
            try:
                f.write(b"\0" * n)
                f.flush()
            except OSError:
                break
            free -= n
