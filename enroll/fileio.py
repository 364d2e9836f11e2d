"""Writing files whole or not at all, by one writer at a time.

Every file enroll writes goes through `atomic_path` (or its two shorthands): the bytes go to a
temporary name beside the target, are flushed to the disk and checked, and only then renamed over
the target. A full disk, a crash or a Ctrl-C leaves the old file as it was and no temporary file
behind (a SIGKILL can leave a `.enroll-tmp-*` file, which is never read and is removed by the next
writer of the same folder that calls `remove_stale_temps`).

`writer_lock` makes one process at a time the writer of a folder: an OS-level lock (`flock`) on
`<folder>/.enroll.lock`, which the kernel releases when the process dies, so a killed run never
leaves a stale lock. The lock file says who holds it, so a second run is refused in one line
naming the first.
"""

from __future__ import annotations

import datetime as _dt
import errno
import json
import logging
import os
import sys
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from enroll.errors import BusyError, StorageError

log = logging.getLogger(__name__)

TEMP_PREFIX = ".enroll-tmp-"
LOCK_NAME = ".enroll.lock"


def describe_os_error(e: OSError) -> str:
    """The OS's words for an OSError ("No space left on device"), without Python's wrapping."""
    return e.strerror or str(e)


def fsync_dir(folder: Path) -> None:
    """Make a rename in `folder` durable (best effort: some file systems refuse a directory fd)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextmanager
def atomic_path(
    path: Path | str,
    *,
    check: Callable[[Path], None] | None = None,
    suffix: str | None = None,
    durable: bool = True,
) -> Iterator[Path]:
    """Yield a fresh temporary path beside `path` to write; on a clean exit, put it in place.

    The caller (or a library it calls: open3d, h5py, trimesh) writes the whole file at the yielded
    path. After the block the file is flushed to the disk (fsync), `check(tmp)` runs if given
    (raise to reject the file: a read-back, a size), and the file is renamed over `path`. If the
    block, the flush or the check fails, the temporary file is removed, `path` keeps its old
    content, and an OSError becomes a StorageError naming `path`.

    suffix: the temporary name's ending (default: `path`'s own), for writers that choose the
        format by the file name.
    durable: fsync the file (and the folder after the rename), so that a power cut cannot
        leave the new name on a torn file. Without it the rename is still atomic for every
        process (a crash or a kill leaves the old file), and a full disk still fails the write
        itself; only for files whose readers check them whole (the shards' sha256 in their
        manifest, which verify reads).
    """
    path = Path(path)
    folder = path.parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(
            dir=folder,
            prefix=TEMP_PREFIX + path.name + ".",
            suffix=path.suffix if suffix is None else suffix,
        )
        # mkstemp makes the file 0600: give it the old file's mode, or what open() would give
        os.fchmod(fd, _mode_for(path))
        os.close(fd)
    except OSError as e:
        raise StorageError(f"cannot write {path}: {describe_os_error(e)}") from e
    tmp = Path(name)
    try:
        yield tmp
        if durable:
            _fsync_file(tmp)
        if check is not None:
            check(tmp)
        os.replace(tmp, path)
        if durable:
            fsync_dir(folder)
    except OSError as e:
        _remove(tmp)
        raise StorageError(f"cannot write {path}: {describe_os_error(e)}") from e
    except BaseException:
        _remove(tmp)
        raise


def write_bytes_atomic(path: Path | str, data: bytes | memoryview) -> None:
    """Write `data` as the whole of `path`, or leave `path` as it was (StorageError)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)


def write_text_atomic(path: Path | str, text: str) -> None:
    """Write UTF-8 `text` as the whole of `path`, or leave `path` as it was (StorageError)."""
    write_bytes_atomic(path, text.encode("utf-8"))


def remove_stale_temps(folder: Path) -> int:
    """Remove `.enroll-tmp-*` files a killed writer left in `folder`; call it holding the lock."""
    n = 0
    for p in Path(folder).glob(TEMP_PREFIX + "*"):
        _remove(p)
        n += 1
    return n


def _mode_for(path: Path) -> int:
    try:
        return os.stat(path).st_mode & 0o7777
    except OSError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask


def _fsync_file(p: Path) -> None:
    fd = os.open(p, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _remove(p: Path) -> None:
    try:
        p.unlink()
    except OSError:
        pass


# ---------------------------------------------------------------- one writer at a time


@contextmanager
def writer_lock(folder: Path | str, what: str) -> Iterator[None]:
    """Hold `folder`'s writer lock for the block; BusyError at once if another process holds it.

    what: what this run does, for the message another run prints ("enroll synthesize").
    The lock is released when the block ends or the process dies (the kernel drops flock locks
    with their last file descriptor, so forked workers hold it until they exit too). Re-entrant
    within a process: a nested call for the same folder does nothing.
    """
    folder = Path(folder)
    key = str(folder.resolve())
    if key in _HELD:
        yield
        return
    try:
        import fcntl
    except ImportError:  # not POSIX: no OS lock to take
        log.warning("no file locking on this platform: run one enroll writer per folder")
        yield
        return
    lock = folder / LOCK_NAME
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    except OSError as e:
        raise StorageError(f"cannot write to {folder}: {describe_os_error(e)}") from e
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise StorageError(f"cannot lock {lock}: {describe_os_error(e)}") from e
            raise BusyError(
                f"{folder} is in use by {_holder(fd)}: wait for it to finish, or stop it"
            ) from None
        _write_holder(fd, what)
        _HELD.add(key)
        try:
            yield
        finally:
            _HELD.discard(key)
    finally:
        os.close(fd)  # releases the lock (forked children keep theirs until they exit)


_HELD: set[str] = set()


def _write_holder(fd: int, what: str) -> None:
    info = {
        "pid": os.getpid(),
        "what": what,
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]) if sys.argv else "",
        "since": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
    }
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
    except OSError:  # a full disk: the lock holds all the same, only the message is poorer
        pass


def _holder(fd: int) -> str:
    try:
        info: Any = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
        return f"another {info['what']} (pid {info['pid']}, since {info['since']})"
    except (OSError, ValueError, KeyError, TypeError):
        return "another enroll run"
