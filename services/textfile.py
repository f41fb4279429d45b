"""Writing the files users keep (profiles, terrain libraries, run outputs) without ever leaving half of one.

A calibration, a simulation or a paper run may be interrupted, fail on a full disk or race another
run on the same file; each of these must leave the previous file as it was. Text files are
therefore written to a unique temporary name beside the target and renamed over it when complete
(`replace_text_atomically`), and output directories are made, or refused, before any computing
(`make_directory`).
"""

from __future__ import annotations

import errno
import os
import secrets
import stat
from collections.abc import Callable
from pathlib import Path


def make_directory(path: str | Path) -> None:
    """Create ``path`` with its parents, refusing a file in its place as "Not a directory" (mkdir
    says "File exists", which reads as if the directory were there)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR), str(path))
    path.mkdir(parents=True, exist_ok=True)


def replace_text_atomically(path: str | Path, text: str, *, check: Callable[[Path], object] | None = None) -> Path:
    """Write ``text`` over ``path`` through a temporary file in the same directory, renamed into place
    only when complete and accepted by ``check(temporary_path)`` (which raises to refuse it).

    A crash, a full disk or a refused check leaves the old file untouched and no temporary file
    behind, and the temporary name is unique, so concurrent writers never write into or delete each
    other's. A symlink is followed (the file it points to is replaced, the link stays) and an existing
    file keeps its permission bits, so a group-writable fleet library stays shared; a new file gets
    the umask's. Used for the terrain library and for ``calibrate friction``'s profile rewrite.
    Returns the path written (symlinks resolved).
    """
    target = Path(os.path.realpath(path))
    try:
        mode = stat.S_IMODE(target.stat().st_mode)
    except FileNotFoundError:
        mode = None
    tmp = target.with_name(f".{target.name}.{secrets.token_hex(4)}.tmp")
    fh = open(tmp, "x", encoding="utf-8")  # "x": never take over another writer's file
    try:
        with fh:
            if mode is not None:
                os.fchmod(fh.fileno(), mode)
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        if check is not None:
            check(tmp)
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return target
