"""Atomic file writes: a reader sees the old file or the new one, never half of one.

Every result, log snapshot and checkpoint of ctxctrl is written through :func:`atomic_write_bytes` (or its
text / pandas / torch wrappers): the data go to a temporary file in the same folder, are flushed to disk,
and the temporary file is renamed over the target (``os.replace`` is atomic on POSIX). A write that fails
(disk full, SIGKILL) leaves the target as it was and at most a ``.<name>.tmp-*`` file beside it.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

__all__ = ["atomic_write_bytes", "atomic_write_text", "atomic_write_frame", "atomic_torch_save", "fsync_dir",
           "ordinary_permissions"]


def ordinary_permissions(path, folder: bool = False) -> None:
    """Give ``path`` the mode a plain ``open``/``mkdir`` would (``0o666``/``0o777`` less the umask):
    ``mkstemp``/``mkdtemp`` make owner-only files, but results and checkpoints are ordinary files."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, (0o777 if folder else 0o666) & ~umask)


def fsync_dir(folder) -> None:
    """Flush a folder's entries (renames, new files) to disk; a no-op where folders cannot be opened."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _atomic_write(path, write) -> Path:
    """Call ``write(fileobj)`` on a temporary file beside ``path`` (its folder created if need be), then
    rename it over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=path.parent)
    try:
        ordinary_permissions(tmp)
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    fsync_dir(path.parent)
    return path


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file + rename); returns ``path``."""
    return _atomic_write(path, lambda f: f.write(data))


def atomic_write_text(path, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically (temporary file + rename); returns ``path``."""
    return atomic_write_bytes(path, text.encode(encoding))


def atomic_write_frame(path, frame) -> Path:
    """A pandas frame as CSV (no index) at ``path``, atomically."""
    return atomic_write_text(path, frame.to_csv(index=False))


def atomic_torch_save(path, obj) -> Path:
    """``torch.save(obj)`` to ``path`` atomically."""
    import torch

    return _atomic_write(path, lambda f: torch.save(obj, f))
