"""The one on-disk format of every cache: a numpy ``.npz`` of named arrays with the fingerprint of
what they were computed from, written atomically.

A file with another fingerprint is stale and recomputed silently; a damaged one (truncated, not an
archive, missing arrays) is recomputed too, after one warning line naming it. Files that are inputs
rather than caches (a training set's object files) are read with ``read_arrays``, which raises
``InputError`` instead.
"""

from __future__ import annotations

import hashlib
import json
import logging
import warnings
import zipfile
from pathlib import Path

import numpy as np

from regrace_slam.errors import InputError, InputWarning
from regrace_slam.io.atomic import atomic_open

STORE_VERSION = 1
log = logging.getLogger(__name__)
_META = ("store_version", "fingerprint")


def fingerprint(payload: object, length: int = 16) -> str:
    """A short digest of ``payload`` (anything JSON can write, keys sorted)."""
    text = json.dumps(payload, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:length]


def files_signature(paths) -> str | None:
    """Name, size and modification time of each file, as one digest: files written again (a sequence
    simulated or copied again into the same folder) give another one. None for no files."""
    h = hashlib.sha256()
    count = 0
    for path in paths:
        st = Path(path).stat()
        h.update(f"{Path(path).name}:{st.st_size}:{st.st_mtime_ns};".encode())
        count += 1
    return h.hexdigest()[:16] if count else None


def save_arrays(path: str | Path, key: str, arrays: dict[str, np.ndarray], compress: bool = False) -> None:
    """Write ``arrays`` to ``path`` tagged with the fingerprint ``key``."""
    bad = [name for name in arrays if name in _META]
    if bad:
        raise ValueError(f"array names {bad} are reserved by the store")
    write = np.savez_compressed if compress else np.savez
    with atomic_open(path, "wb") as fh:
        write(fh, store_version=np.int64(STORE_VERSION), fingerprint=np.str_(key), **arrays)


def read_arrays(path: str | Path, required: tuple[str, ...] = ()) -> tuple[str, dict[str, np.ndarray]]:
    """(fingerprint, arrays) of a store file; ``InputError`` naming it when it is missing, damaged,
    of another store version or lacks one of ``required``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file not found")
    if not zipfile.is_zipfile(path):  # np.load would take it for a pickle and say so
        raise InputError(path, "damaged or not a regrace-slam store file (not an .npz archive)")
    try:
        with np.load(path, allow_pickle=False) as npz:
            data = {name: npz[name] for name in npz.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        problem = f"damaged or not a regrace-slam store file ({type(err).__name__}: {err})"
        raise InputError(path, problem) from None
    missing = [name for name in (*_META, *required) if name not in data]
    if missing:
        raise InputError(path, f"not a regrace-slam store file of this kind: no {', '.join(missing)}")
    if int(data["store_version"]) != STORE_VERSION:
        version = int(data["store_version"])
        raise InputError(path, f"store version {version}, this version reads {STORE_VERSION}")
    key = str(data.pop("fingerprint"))
    data.pop("store_version")
    return key, data


def load_arrays(path: str | Path, key: str, required: tuple[str, ...] = ()) -> dict[str, np.ndarray] | None:
    """The arrays of a cache file written under fingerprint ``key``; None when the file is missing,
    stale or damaged (damage gets a warning: the entry is recomputed)."""
    path = Path(path)
    if not path.is_file():
        log.debug("%s: not cached yet", path)
        return None
    try:
        stored, data = read_arrays(path, required)
    except InputError as err:
        warnings.warn(f"{err.path}: {err.problem}; recomputing it", InputWarning, stacklevel=2)
        return None
    if stored != key:
        log.info("%s: computed from other inputs or settings (fingerprint %s, now %s): recomputing it",
                 path, stored, key)
        return None
    return data
