"""Atomic file writes: the one way this project writes a file that others read. A file is
either its old self or complete, never half-written (a killed process leaves only a
hidden temporary beside it, which the next write replaces). And a file's sha256, the
identity of a model in the records that name one."""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path beside `path` (same folder, same extension, so that writers which
    pick a format from it still work); renamed onto `path` when the block succeeds,
    removed when it fails. The file gets the usual permissions (not mkstemp's 0600)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # One name per target: what a killed writer left is replaced by the next write. (So
    # one writer per path at a time, which is how the project writes.)
    tmp = path.with_name(f".{path.name}.tmp{path.suffix}")
    try:
        yield tmp
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_json(path: str | Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2) + "\n").encode())


def why_unwritable(path: str | Path | None) -> str | None:
    """Why this process could not write the file `path` ("PATH: cannot write it: ..."), or
    None when it can (or `path` is None): asked before the work whose result the file is to
    hold. Tries it: makes the folders, writes and removes atomic_path's temporary, then
    removes the folders it made (a refused command leaves nothing behind)."""
    if path is None:
        return None
    path = Path(path)
    if path.is_dir():
        return f"{path}: cannot write it: it is a folder"
    above = next((d for d in path.parents if d.exists() or d.is_symlink()), None)
    if above is not None and not above.is_dir():
        what = "a broken link" if not above.exists() else "a file, not a folder"
        return f"{path}: cannot write it: {above} is {what}"
    made = [d for d in path.parents if not d.exists()]  # deepest first
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp{path.suffix}")
        tmp.write_bytes(b"")
        tmp.unlink()
    except OSError as e:
        return f"{path}: cannot write it: {e.strerror or e}"
    finally:
        for d in made:
            if d.is_dir():
                d.rmdir()
    return None


def file_sha256(path: str | Path) -> str:
    """The hex sha256 of a file's bytes (a model's identity in records)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()
