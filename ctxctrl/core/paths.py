"""Where the package's own files lie: the shipped checkpoints folder.

Here, below both :mod:`ctxctrl.core.safe_io` (which never writes into that folder) and :mod:`ctxctrl.model.checkpoint`
(which reads the shipped controllers from it), so neither needs the other for it.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["shipped_checkpoints_dir"]

#: the ``ctxctrl`` package folder (this module may sit in a sub-package: one level up per dot of its package)
_PACKAGE = Path(__file__).resolve().parents[__package__.count(".")]


def shipped_checkpoints_dir() -> Path:
    """The folder of the shipped checkpoints: ``ctxctrl/checkpoints`` inside an installed package, else the
    source checkout's ``checkpoints/`` (the first of them holding a class folder with a ``controller.pt``;
    where neither does, the installed location, for the message)."""
    for folder in (_PACKAGE / "checkpoints", _PACKAGE.parent / "checkpoints"):
        if any(folder.glob("*/controller.pt")):
            return folder
    return _PACKAGE / "checkpoints"
