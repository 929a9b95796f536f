"""Atomic writes: a temporary file in the target folder, then a rename, so a crash never
leaves a half-written output behind."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from regrace_slam.errors import InputError


def output_folder(path: str | Path) -> Path:
    """``path``, checked to be a folder that outputs can be written into, or one error naming it:
    before any work, so that an unusable ``--out`` costs nothing. Folders the check creates are
    removed again; the writers create them when they write."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(path, "the output folder exists and is not a folder")
    missing = [p for p in [path, *path.parents] if not p.exists()]
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
        for folder in missing:
            folder.rmdir()
    except NotADirectoryError:
        raise InputError(path, "cannot create the output folder: a parent is a file") from None
    except PermissionError:
        raise InputError(path, "no permission to write into the output folder") from None
    except OSError as err:
        raise InputError(path, f"cannot write into the output folder ({err.strerror or err})") from None
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds.

    For writers that want a file name (numpy, open3d, matplotlib)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix or ".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes 0600; outputs get the usual permissions
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "w") -> Iterator[IO]:
    """Open a temporary file beside ``path`` for writing; rename it onto ``path`` on success."""
    with atomic_path(path) as tmp, open(tmp, mode) as fh:
        yield fh


def atomic_write_text(path: str | Path, text: str) -> None:
    with atomic_open(path, "w") as fh:
        fh.write(text)
