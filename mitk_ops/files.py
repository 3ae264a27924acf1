"""Files as bytes: content hashes and atomic writes with ordinary permissions.

The one home of these for every layer (the readers and writers in `mitk_ops.imageio`, the
store, the tasks); nothing here needs numpy, so light commands can use it.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

__all__ = ["sha256_file", "process_umask", "atomic_write_bytes"]


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file's content (read in chunks: products can be large).

    Examples
    --------
    >>> import tempfile
    >>> path = Path(tempfile.mkdtemp()) / "empty"
    >>> path.write_bytes(b"")
    0
    >>> sha256_file(path)
    'e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855'
    """
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def process_umask() -> int:
    """The process's file-mode creation mask (e.g. ``0o022``), read without changing it.

    Linux reports it in ``/proc/self/status``; elsewhere it is read by setting and restoring
    it (not thread-safe, hence the preference for ``/proc``).
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write `data` to `path` via a temporary file in the same folder and a rename.

    A reader never sees a half-written file, and a crash leaves only a ``.tmp`` file behind.
    The file gets the mode an ordinary ``open(path, "w")`` would give it (``0o666`` less the
    process umask, e.g. ``0o644``): `tempfile.mkstemp` alone would leave it private (``0o600``)
    and unreadable to a web server or a colleague.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~process_umask())
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
