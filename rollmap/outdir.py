"""Output directories of the CLI's long runs (`rollmap sim`, `rollmap paper`): files are staged
inside the directory and renamed into place at the end, so an interrupted or failed run never
leaves a truncated file under its final name, nor one beside another run's files."""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

from services.textfile import make_directory


def staging_dir(out: Path) -> Path:
    """Create the output directory ``out`` and a fresh staging directory inside it (returned).

    Called before any computing, so an ``--out`` that is a file or cannot be written fails at once
    instead of after the run; the staging directory is on the same file system as ``out``, so its
    files reach their final names by rename, complete or not at all.
    """
    make_directory(out)
    return Path(tempfile.mkdtemp(prefix=".staging-", dir=out))


def publish(staging: Path, out: Path, names: list[str], *, stale: tuple[str, ...] = ()) -> None:
    """Remove ``stale`` files of an earlier run from ``out``, then rename ``names`` from ``staging``
    into ``out`` in that order (the file that makes the set usable last) and remove ``staging``."""
    for name in stale:
        (out / name).unlink(missing_ok=True)
    for name in names:
        os.replace(staging / name, out / name)
    staging.rmdir()


def output_error(command: str, out: Path, exc: OSError) -> int:
    """One line on stderr naming the output directory and the OS's reason; exit status 2."""
    print(f"rollmap {command}: cannot write to --out {out}: {exc.strerror or exc}", file=sys.stderr)
    return 2
