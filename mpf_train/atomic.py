"""Atomic, durable file writes.

Every file a run publishes (results, tables, figures, per-scene values, calibration records,
checkpoints, the store) is written the same way: to a hidden temporary file beside the
target, flushed and ``fsync`` ed, renamed over the target (``os.replace``, atomic on POSIX),
then the folder is ``fsync`` ed so the rename itself survives a power loss. A reader therefore
sees the previous complete file or the new complete file, never a part; a failure (a full disk,
a killed process) leaves the previous file untouched, removes the temporary one (a SIGKILL can
leave a hidden ``.<name>.tmp-*`` file that nothing reads) and raises an ``OSError`` naming the
target. A failure of the folder's ``fsync`` after the rename is an ``OSError`` saying that the
new file is in place but its rename may not be durable. What :func:`fsync_path` skips (and
says so) is in its docstring.
"""
from __future__ import annotations

import contextlib
import errno
import json
import os
import warnings
from pathlib import Path
from typing import Iterator


def fsync_path(path: str | Path) -> None:
    """``fsync`` a file or a folder.

    - A file that cannot be opened (or whose ``fsync`` fails) is an ``OSError`` naming it:
      skipping it would publish a file that may not be on the disk.
    - A folder is opened with ``O_DIRECTORY``. On a platform that has no ``O_DIRECTORY`` (it
      cannot open folders, e.g. Windows) the folder is skipped silently; where the platform can
      but this folder cannot be opened (e.g. no read permission) a ``RuntimeWarning`` names the
      folder and the cause and the call returns: the files in it are written, only the
      durability of the last rename in it is not assured.
    - An ``fsync`` refused with ``EINVAL`` / ``EBADF`` (folders on some file systems) is skipped.
    """
    path = Path(path)
    is_dir = path.is_dir()
    if is_dir and not hasattr(os, "O_DIRECTORY"):  # the platform cannot open folders
        return
    flags = os.O_RDONLY | (os.O_DIRECTORY if is_dir else 0)
    try:
        fd = os.open(path, flags)
    except OSError as exc:
        if is_dir:
            warnings.warn(f"could not open the folder {path} to fsync it ({exc.strerror or exc}): a rename in it may not "
                          "survive a power loss", RuntimeWarning, stacklevel=2)
            return
        raise OSError(exc.errno, f"could not open {path} to fsync it ({exc.strerror or exc})") from exc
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
    rename, fsync the folder); on a failure before the rename remove it and keep the previous
    ``path``; a failure of the folder's fsync after it says that the new file is in place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    replaced = False
    try:
        yield tmp
        fsync_path(tmp)
        os.replace(tmp, path)
        replaced = True
        fsync_path(path.parent)
    except BaseException as exc:
        if replaced:  # the new file is the target now: only the folder's fsync failed
            if isinstance(exc, OSError):
                raise OSError(exc.errno, f"{path} is written and in place (the new file), but the fsync of its folder "
                                         f"{path.parent} failed ({exc.strerror or exc}): its rename may not survive a "
                                         "power loss") from exc
            raise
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


STAGING_PREFIX = ".staging-"


@contextlib.contextmanager
def publish_set(folder: str | Path, last: str = "results.json") -> Iterator[Path]:
    """Publish a set of files into ``folder`` together: yield a hidden staging folder inside it
    (``.staging-<pid>``) to write every file of the set to; on success remove ``folder/last``,
    move every staged file into ``folder`` (``os.replace``), ``last`` after all the others,
    ``fsync`` the folder and remove the staging folder. ``last``'s presence therefore means the
    whole set beside it is from one run: a failure or a kill while the set is written leaves
    ``folder`` as it was (the previous set, ``last`` included; the hidden staging folder, which
    nothing reads, is removed at the next publish), and a kill while the files are moved leaves
    no ``last`` (an incomplete set, seen as such). Files of ``folder`` that the set does not
    hold are never touched, but those of the set published before (listed in the hidden
    ``.<last>.set``) that this one lacks are removed: the folder holds one set."""
    import shutil

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.glob(f"{STAGING_PREFIX}*"):  # leftovers of killed runs
        shutil.rmtree(old, ignore_errors=True)
    stage = folder / f"{STAGING_PREFIX}{os.getpid()}"
    stage.mkdir()
    try:
        yield stage
        names = sorted(p.name for p in stage.iterdir() if not p.name.startswith("."))
        if any((stage / n).is_dir() for n in names):
            raise ValueError(f"publish_set: only files can be published, {stage} holds a folder")
        manifest = folder / f".{last}.set"  # the files of the set published last, one per line
        previous = set(manifest.read_text().split("\n")) - {""} if manifest.is_file() else set()
        (stage / manifest.name).write_text("\n".join(names) + "\n")
        fsync_tree(stage)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(folder / last)
        fsync_path(folder)
        for name in sorted(previous - set(names)):  # the previous set's files this one lacks (figures not made)
            if "/" not in name and name != manifest.name:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(folder / name)
        for name in [n for n in names if n != last] + [manifest.name] + ([last] if last in names else []):
            os.replace(stage / name, folder / name)
        fsync_path(folder)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


__all__ = ["atomic_path", "fsync_path", "fsync_tree", "publish_set", "write_json_atomic", "write_text_atomic"]
