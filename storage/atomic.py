"""Durable, atomic file operations: the only way the writer changes a dataset's live layout.

Two primitives keep every saved file intact across a kill -9 or a power loss:

* ``replace_atomic`` for mutable metadata (info.json, stats.json, tasks.parquet, sidecars): the new
  content goes to a temporary file in the same directory, is fsync'd, then ``os.replace``d over the old
  one and the directory is fsync'd — a reader sees the old file or the new one, never a mix.
* ``publish_no_clobber`` for immutable episode files (parquet, mp4): a finished, fsync'd file is
  hard-linked to its final name, which fails if that name exists, so nothing saved is overwritten.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from storage.errors import DatasetError, storage_error


def fsync_file(path: Path) -> None:
    """Flush a file's data and metadata to stable storage."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path: Path) -> None:
    """Flush a directory's entries (new names, renames) to stable storage."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def make_dirs(path: Path) -> list[Path]:
    """Create ``path`` and missing parents; returns the directories created (parents first)."""
    created: list[Path] = []
    missing = []
    p = path
    while not p.exists():
        missing.append(p)
        p = p.parent
    for d in reversed(missing):
        try:
            d.mkdir()
        except FileExistsError:
            continue
        except OSError as exc:
            raise storage_error(exc, f"creating directory {d}") from exc
        created.append(d)
    return created


def sync_new_dirs(created: list[Path]) -> None:
    """fsync each newly created directory and its parent, so the new names survive power loss."""
    for d in created:
        fsync_dir(d)
        fsync_dir(d.parent)


def write_file_durable(path: Path, writer: Callable[[Path], None]) -> None:
    """Run ``writer(path)`` to create ``path`` and fsync it; OS errors become ``StorageError``."""
    try:
        writer(path)
        fsync_file(path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            path.unlink()
        raise storage_error(exc, f"writing {path}") from exc


def replace_atomic(path: Path, writer: Callable[[Path], None]) -> None:
    """Atomically replace (or create) ``path`` with what ``writer(tmp_path)`` writes."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    write_file_durable(tmp, writer)
    try:
        os.replace(tmp, path)
        fsync_dir(path.parent)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise storage_error(exc, f"replacing {path}") from exc


def replace_bytes_atomic(path: Path, data: bytes) -> None:
    replace_atomic(path, lambda p: p.write_bytes(data))


def dumps_json(obj: Any) -> bytes:
    return (json.dumps(obj, indent=2, ensure_ascii=False) + "\n").encode("utf-8")


def replace_json_atomic(path: Path, obj: Any) -> None:
    replace_bytes_atomic(path, dumps_json(obj))


def publish_no_clobber(src: Path, dst: Path) -> bool:
    """Give the finished file ``src`` its final name ``dst`` without ever overwriting a file.

    Returns False when ``dst`` already holds the same bytes (a commit resumed after a crash) and
    raises ``DatasetError`` when it holds something else. The caller fsyncs ``dst``'s directory.
    """
    try:
        os.link(src, dst)
    except FileExistsError:
        if src.exists() and _same_content(src, dst):
            return False
        raise DatasetError(f"refusing to overwrite existing file {dst}") from None
    except OSError as exc:
        raise storage_error(exc, f"publishing {dst}") from exc
    return True


def _same_content(a: Path, b: Path) -> bool:
    if os.path.samefile(a, b):
        return True
    if a.stat().st_size != b.stat().st_size:
        return False
    with a.open("rb") as fa, b.open("rb") as fb:
        while True:
            ca, cb = fa.read(1 << 20), fb.read(1 << 20)
            if ca != cb:
                return False
            if not ca:
                return True
