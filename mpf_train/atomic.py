"""Atomic, durable file writes.

Every file a run publishes (results, tables, figures, per-scene values, calibration records,
checkpoints, the store) is written the same way: to a hidden temporary file beside the
target, flushed and ``fsync`` ed, renamed over the target (``os.replace``, atomic on POSIX),
then the folder is ``fsync`` ed so the rename itself survives a power loss. A reader therefore
sees the previous complete file or the new complete file, never a part; a failure (a full disk,
a killed process) leaves the previous file untouched, removes the temporary one (a SIGKILL can
leave a hidden ``.<name>.tmp-*`` file that nothing reads) and raises an ``OSError`` naming the
target.
"""
from __future__ import annotations

import contextlib
import errno
import json
import os
from pathlib import Path
from typing import Iterator


def fsync_path(path: str | Path) -> None:
    """``fsync`` a file or a folder (folders: where the platform allows opening them)."""
    flags = os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if Path(path).is_dir() else 0)
    try:
        fd = os.open(path, flags)
    except OSError:  # e.g. folders on platforms that cannot open them
        return
    try:
        os.fsync(fd)
    except OSError as exc:
        if exc.errno not in (errno.EINVAL, errno.EBADF):  # folders on some file systems
            raise
    finally:
        os.close(fd)


def fsync_tree(root: str | Path) -> None:
    """``fsync`` every file under ``root``, then every folder bottom-up (before publishing a
    folder by renaming it)."""
    root = Path(root)
    for folder, dirs, files in os.walk(root, topdown=False):
        for name in files:
            fsync_path(Path(folder) / name)
        fsync_path(folder)


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path to write ``path``'s new content to; on success publish it (fsync,
    rename, fsync the folder), on any failure remove it and keep the previous ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    try:
        yield tmp
        fsync_path(tmp)
        os.replace(tmp, path)
        fsync_path(path.parent)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(exc, OSError) and str(path) not in str(exc):
            raise OSError(exc.errno, f"could not write {path} ({exc.strerror or exc}); the previous file, if any, "
                                     "is unchanged") from exc
        raise


def write_text_atomic(text: str, path: str | Path) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_json_atomic(obj, path: str | Path) -> Path:
    return write_text_atomic(json.dumps(obj, indent=2, default=float), path)


__all__ = ["atomic_path", "fsync_path", "fsync_tree", "write_json_atomic", "write_text_atomic"]
