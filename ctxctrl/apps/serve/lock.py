"""The lock of a ``ctxctrl serve`` loop (:class:`LoopLock`): an ``flock`` on ``<log>.lock`` beside its log, so a
second ``serve`` of the same loop is refused at once.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

from ...core.safe_io import check_target, make_folder

__all__ = ["LoopLock"]


class LoopLock:
    """An exclusive ``flock`` on ``<log>.lock``: a second ``serve`` of the same loop is refused at once."""

    def __init__(self, log: Path):
        self.path = Path(str(log) + ".lock")
        self.fd = None

    def __enter__(self):
        check_target(self.path)
        make_folder(self.path.parent)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            other = os.pread(fd, 64, 0).decode(errors="replace").strip()
            os.close(fd)
            raise ValueError(
                f"another ctxctrl serve runs this loop (lock {self.path} held by pid {other or '?'}); stop it first"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        self.fd = fd
        return self

    def __exit__(self, *exc):
        if self.fd is not None:
            os.close(self.fd)  # releases the flock; the file stays (removing it would race a waiting serve)
            self.fd = None
