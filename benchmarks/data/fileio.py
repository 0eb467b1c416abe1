"""Atomic writes and file checksums for what the benchmarks write: demonstration shards, meta.json, results.

    with atomic_open(path, "wb") as f: np.savez(f, **arrays)     # or write_json(path, obj)

A file is written under a temporary name in its own directory, flushed to disk and os.replace'd over
the target: a reader sees the old file or the new one, never half of one, and an interrupted writer
(an exception, Ctrl-C) leaves nothing behind. file_sha256 is the checksum benchmarks.data.shards records
for each shard and verifies. Standard library only (imports nothing of the project).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from collections.abc import Iterator
from typing import IO, Any


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w") -> Iterator[IO]:
    """An open file ("w" text or "wb" bytes) that replaces `path` only once the block completes."""
    if mode not in ("w", "wb"):
        raise ValueError(f"mode: expected 'w' or 'wb', got {mode!r}")
    path = os.fspath(path)
    tmp = f"{path}.{os.getpid()}.tmp"  # per process: two writers of one path never share a temporary
    try:
        with open(tmp, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())  # the bytes are on disk before the name points at them
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_json(path: str | os.PathLike, obj: Any, *, indent: int = 1) -> None:
    """json.dump(obj) to path, atomically."""
    with atomic_open(path) as f:
        json.dump(obj, f, indent=indent)


def write_text(path: str | os.PathLike, text: str) -> None:
    """text to path, atomically."""
    with atomic_open(path) as f:
        f.write(text)


def file_sha256(path: str | os.PathLike, chunk: int = 1 << 22) -> str:
    """sha256 hex of a file's bytes, read in 4 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()
