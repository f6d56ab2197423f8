"""Atomic file writes: a crash leaves the previous file or the new one, never a torn one.

Every writer here writes a temporary file in the destination's folder (so that the final rename
stays on one file system), ``fsync``\\ s it, ``os.replace``\\ s it onto the destination and
``fsync``\\ s the folder, so that the rename itself survives a power cut.

Example:
    >>> import tempfile
    >>> path = atomic_write_json(tempfile.mkdtemp() + "/a.json", {"b": 1})
    >>> path.read_text()
    '{\\n  "b": 1\\n}\\n'
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

__all__ = ["atomic_write_bytes", "atomic_write_json", "atomic_write_text", "sha256_file"]


def _fsync_dir(path: Path) -> None:
    # Makes the rename itself durable; not available on every platform (e.g. Windows).
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Writes ``data`` to ``path`` atomically (tmp in the same folder + fsync + ``os.replace``).

    Args:
        path: destination file; its folder is created if needed.
        data: the bytes to write.

    Returns:
        The destination path.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Writes ``text`` (UTF-8) to ``path`` atomically; see :func:`atomic_write_bytes`."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Writes ``obj`` as indented JSON with sorted keys to ``path`` atomically (``NaN`` is refused)."""
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n")


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 22) -> str:
    """The hex sha256 of the file at ``path``, read in ``chunk``-byte blocks.

    Example:
        >>> import tempfile
        >>> sha256_file(atomic_write_bytes(tempfile.mkdtemp() + "/x", b""))[:12]
        'e3b0c44298fc'
    """
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()
