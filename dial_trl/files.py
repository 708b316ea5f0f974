"""File and directory writes that never leave a half-written one, and telling a full disk from other I/O errors."""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` through a temporary file in the same directory and ``os.replace``."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same directory and :func:`durable_replace`: the
    path holds the old contents or the new ones, never a part (a full disk leaves nothing behind), also after a
    power loss."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with tmp.open("wb") as f:
            f.write(data)
        durable_replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def publish_directory(target: str | Path, write: Callable[[Path], object], *, done: str) -> Path:
    """Make the directory ``target`` once: unless ``target/done`` exists already, ``write(tmp)`` fills a fresh
    directory beside it, which is then renamed into place. A reader never sees half a directory, a failed write
    leaves nothing, and of two processes writing the same ``target`` one rename wins and the other's copy is
    dropped (``done`` names the file that marks a finished directory)."""
    target = Path(target)
    if (target / done).is_file():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=target.parent))
    try:
        write(tmp)
        os.replace(tmp, target)
    except OSError:
        if not (target / done).is_file():  # not another writer's directory that won the rename
            raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return target


def file_sha256(path: str | Path) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def durable_replace(tmp: Path, path: Path) -> None:
    """``os.replace(tmp, path)`` after the temporary file's data reached the disk (``fsync``), then the directory's
    entry too: without the first, a crash soon after can leave ``path`` renamed but empty on file systems that
    order metadata before data (ext4 ``data=writeback``, XFS)."""
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    try:
        dir_fd = os.open(path.parent, os.O_RDONLY)
    except OSError:  # a directory that cannot be opened (some network file systems): the rename stands
        return
    try:
        os.fsync(dir_fd)
    except OSError:
        pass
    finally:
        os.close(dir_fd)


def protected_path(out: Path) -> str | None:
    """Why ``out`` (resolved) must never be replaced or written into as a build or run directory (None when it
    may): the working directory or one of its parents, a directory holding this package, the home directory, the
    filesystem root."""
    here = Path.cwd().resolve()
    package = Path(__file__).resolve().parents[1]
    if out == here or out in here.parents:
        return "it is the working directory or one of its parents"
    if out == package or out in package.parents:
        return "it holds the dial_trl source tree"
    if out == Path.home().resolve() or out == Path(out.anchor):
        return "it is the home directory or the filesystem root"
    return None


def is_disk_full(err: BaseException) -> bool:
    """Whether ``err`` (or anything in its cause chain) is a full disk, however the library worded it."""
    import errno

    while err is not None:
        if isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        text = str(err)
        if "No space left" in text or "basic_ios::clear" in text or "ENOSPC" in text:
            return True
        err = err.__cause__ or err.__context__
    return False
