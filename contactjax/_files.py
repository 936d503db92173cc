"""Atomic file writes: a temporary file in the target's directory, fsync, rename, fsync the
directory. A crash or an exception midway leaves the previous file (or none) at the target and
no temporary file behind; readers never see a partial file.
"""

from __future__ import annotations

import contextlib
import os
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO


def fsync_dir(directory: str | os.PathLike) -> None:
    """fsyncs a directory, so a rename inside it survives a crash (no-op where unsupported)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory handles
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike) -> Iterator[BinaryIO]:
    """A binary file to write that replaces `path` only if the `with` block completes.

    The file is `.{name}.tmp-{pid}-{random}` next to `path` (`f.name`), so it can be read back
    inside the block after `f.flush()`. On an exception it is removed and `path` is untouched.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    try:
        with open(tmp, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def atomic_write_bytes(path: str | os.PathLike, payload: bytes) -> None:
    """Writes `payload` to `path` atomically (`atomic_open`)."""
    with atomic_open(path) as f:
        f.write(payload)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Writes `text` (UTF-8) to `path` atomically (`atomic_open`)."""
    atomic_write_bytes(path, text.encode("utf-8"))
