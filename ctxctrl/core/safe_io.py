"""The one write path of ctxctrl, and the defensive readers of the folders it writes.

Writing. Every file the project writes (results, checkpoints, logs, configs, exports, figures) goes through
this module, which

- never follows a symbolic link: a target that is a link is refused (:func:`check_target`), appends open
  with ``O_NOFOLLOW``, and the folders it creates are checked to be real folders, not links;
- never writes into the shipped checkpoints folder (:func:`~ctxctrl.core.paths.shipped_checkpoints_dir`,
  compared by real path, whatever ``CTXCTRL_CHECKPOINTS`` says), unless ``CTXCTRL_WRITE_SHIPPED=1`` is
  set (:data:`WRITE_SHIPPED_ENV`: the one documented opt-in, for a maintainer replacing a shipped
  controller);
- is atomic: the data go to a temporary file in the same folder, are flushed to disk (``fsync``), renamed
  over the target (``os.replace``, atomic on POSIX) and the folder is flushed. A write that fails (disk
  full, SIGKILL) leaves the target as it was and at most a ``.<name>.tmp-*`` file beside it;
- writes a group of files that belong together (:func:`atomic_write_group`) by writing and flushing every
  temporary file before the first rename, so a failure while writing (disk full, a refused target) changes
  none of them; callers that need to detect a kill between the renames record a content hash (an
  export's description holds the SHA-256 over its graph and itself, :func:`ctxctrl.apps.export.content_hash`).
  A whole folder lands as one unit through a staging folder and one rename (:mod:`ctxctrl.evaluation.folder`).

Reading. :func:`read_regular` opens with ``O_NOFOLLOW | O_NONBLOCK`` and reads only a regular file (a FIFO,
a device or a link named like a log never hangs or redirects a reader), at most a bounded number of
bytes; :func:`parse_json` refuses nesting deeper than ``MAX_SIZE["json_depth"]`` before ``json.loads``
sees it (no RecursionError), non-finite numbers (``1e400``, ``NaN``) and integers of more than
``MAX_SIZE["json_int_digits"]`` digits. A user's config file (TOML or JSON: ``train --config``, ``serve
--config``) is read by :func:`read_config` (or :func:`parse_toml` for text): bounded to
``MAX_SIZE["config_bytes"]``, UTF-8 text (a binary file is named as one), nested at most
``MAX_SIZE["json_depth"]`` levels (dotted keys and tables included), every error a ValueError naming the file.
"""

from __future__ import annotations

import errno
import json
import math
import os
import re
import stat
import tempfile
import tomllib
from pathlib import Path

from .paths import shipped_checkpoints_dir
from .validation import MAX_SIZE, check_depth

__all__ = [
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_write_frame",
    "atomic_torch_save",
    "atomic_write_group",
    "append_text",
    "check_target",
    "make_folder",
    "fsync_dir",
    "ordinary_permissions",
    "UnsafeWriteError",
    "WRITE_SHIPPED_ENV",
    "read_regular",
    "read_text",
    "read_json",
    "read_tail",
    "parse_json",
    "parse_toml",
    "parse_value",
    "read_config",
    "check_depth",
    "json_lines",
    "BadFileError",
    "open_regular",
]

#: Environment variable that lets a write into the shipped checkpoints folder through (value ``1``).
WRITE_SHIPPED_ENV = "CTXCTRL_WRITE_SHIPPED"


class UnsafeWriteError(ValueError):
    """A write refused: its target is a link, not a regular file, or inside the shipped checkpoints."""


class BadFileError(ValueError):
    """A file refused by a reader: not a regular file (a FIFO, a device, a link) or too large."""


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


def _refuse_shipped(path: Path) -> None:
    """UnsafeWriteError if ``path``'s real location is the shipped checkpoints folder or inside it."""
    if os.environ.get(WRITE_SHIPPED_ENV) == "1":
        return
    shipped = Path(os.path.realpath(shipped_checkpoints_dir()))
    real = Path(os.path.realpath(path))
    if real == shipped or shipped in real.parents:
        raise UnsafeWriteError(
            f"{path} is inside the shipped checkpoints folder {shipped}, which ctxctrl never "
            f"writes; write into runs/<name> or another folder (a maintainer replacing a "
            f"shipped controller sets {WRITE_SHIPPED_ENV}=1)"
        )


def check_target(path, folder: bool = False) -> Path:
    """``path`` as a Path if ctxctrl may write it, else UnsafeWriteError saying why.

    Refused: an empty name, a symbolic link (never written through, never replaced), an existing entry of
    the other kind (a folder, a FIFO or a device where a file goes; ``folder``: a file where a folder goes)
    and anything whose real location lies in the shipped checkpoints folder.
    """
    path = Path(path)
    if str(path) in ("", ".") or path.name in ("", ".", ".."):
        raise UnsafeWriteError(f"{str(path)!r} is not a file name to write")
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        st = None
    if st is not None and stat.S_ISLNK(st.st_mode):
        raise UnsafeWriteError(
            f"{path} is a symbolic link; ctxctrl never writes through a link (it could point "
            "at a shipped or foreign file): remove the link or choose another path"
        )
    if st is not None and not (stat.S_ISDIR(st.st_mode) if folder else stat.S_ISREG(st.st_mode)):
        raise UnsafeWriteError(
            f"{path} exists and is not a {'folder' if folder else 'regular file'}; choose another path"
        )
    _refuse_shipped(path)
    return path


def make_folder(folder) -> Path:
    """Create ``folder`` and its missing parents, each checked to be a real folder after its creation (a
    link put there meanwhile is refused); returns ``folder``. Existing parents are taken as they are."""
    folder = Path(folder)
    missing, p = [], folder
    while not os.path.lexists(p) and p != p.parent:
        missing.append(p)
        p = p.parent
    for d in reversed(missing):
        _refuse_shipped(d)
        try:
            os.mkdir(d)
        except FileExistsError:
            pass
        if not stat.S_ISDIR(os.lstat(d).st_mode):
            raise UnsafeWriteError(f"{d} appeared as a link or a file while ctxctrl created it; nothing written")
    if not folder.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, f"{folder} is not a folder", str(folder))
    return folder


def _write_temp(path: Path, write) -> str:
    """A flushed temporary file beside ``path`` holding what ``write(fileobj)`` wrote; its name."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=path.parent)  # O_EXCL: never a link
    try:
        ordinary_permissions(tmp)
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        _unlink(tmp)
        raise
    return tmp


def _unlink(path) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass


def _atomic_write(path, write) -> Path:
    """Call ``write(fileobj)`` on a temporary file beside ``path`` (its folder created if need be), then
    rename it over ``path``; the target checked by :func:`check_target` first."""
    path = check_target(path)
    make_folder(path.parent)
    tmp = _write_temp(path, write)
    try:
        os.replace(tmp, path)  # replaces the entry itself: never writes through a link
    except BaseException:
        _unlink(tmp)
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


def atomic_write_group(files: dict) -> list[Path]:
    """Write several files that belong together: ``{path: bytes}``, renamed in the given order.

    Every target is checked and every temporary file written and flushed before the first rename, so a
    refused target or a failed write (disk full) leaves all of them as they were. A kill between the
    renames can leave the first targets new and the later ones old: a reader that must know records a
    content hash of the earlier files in the last one (see :func:`ctxctrl.apps.export.check_export`).
    """
    paths = [check_target(p) for p in files]
    for p in paths:
        make_folder(p.parent)
    temps = []
    try:
        for p, data in zip(paths, files.values()):
            temps.append(_write_temp(p, lambda f, d=data: f.write(d)))
        for p, tmp in zip(paths, temps):
            os.replace(tmp, p)
    except BaseException:
        for tmp in temps:
            _unlink(tmp)
        raise
    for folder in dict.fromkeys(p.parent for p in paths):
        fsync_dir(folder)
    return paths


def append_text(path, text: str) -> None:
    """Append ``text`` to the regular file ``path`` (created if missing), never through a link or into a
    FIFO (``O_NOFOLLOW | O_NONBLOCK``, then checked to be a regular file)."""
    path = check_target(path)
    make_folder(path.parent)
    flags = os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
    try:
        fd = os.open(path, flags, 0o666)
    except OSError as exc:
        if exc.errno in (errno.ELOOP, errno.ENXIO):
            raise UnsafeWriteError(f"{path} is a link or a FIFO; ctxctrl appends only to regular files") from None
        raise
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise UnsafeWriteError(f"{path} is not a regular file; ctxctrl appends only to regular files")
        data = text.encode("utf-8")
        while data:
            data = data[os.write(fd, data) :]
    finally:
        os.close(fd)


# --------------------------------------------------------------------------------------------- reading


def open_regular(path, follow: bool = False) -> int:
    """A read-only descriptor of the regular file ``path`` (``O_NOFOLLOW | O_NONBLOCK``: never a link,
    never waiting on a FIFO); BadFileError for anything else, FileNotFoundError for a missing file.
    ``follow``: a link to a regular file is read too (a checkpoint a user linked; never a run's file)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC | (0 if follow else os.O_NOFOLLOW))
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise BadFileError(f"{path} is a symbolic link; only regular files are read") from None
        raise
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise BadFileError(f"{path} is not a regular file (a FIFO, a device or a folder); only regular files are read")
    return fd


def read_tail(path, nbytes: int = 65536) -> bytes:
    """The last ``nbytes`` of the regular file ``path`` (see :func:`read_regular`); b"" if it is missing."""
    try:
        fd = open_regular(path)
    except FileNotFoundError:
        return b""
    try:
        size = os.fstat(fd).st_size
        return os.pread(fd, nbytes, max(0, size - nbytes))
    finally:
        os.close(fd)


def read_regular(path, limit: int | None = None) -> bytes:
    """The bytes of the regular file ``path``, at most ``limit`` (default ``MAX_SIZE["file_bytes"]``).

    Raises FileNotFoundError for a missing file and BadFileError (a ValueError) for a link, a FIFO, a
    device or a folder (opened with ``O_NOFOLLOW | O_NONBLOCK``: never waits for a writer) or a file
    larger than ``limit``, each naming the file and the limit.
    """
    limit = MAX_SIZE["file_bytes"] if limit is None else limit
    fd = open_regular(path)
    try:
        st = os.fstat(fd)
        if st.st_size > limit:
            raise BadFileError(f"{path} holds {st.st_size} bytes; at most {limit} are read")
        with os.fdopen(fd, "rb", closefd=False) as f:
            data = f.read(limit + 1)
    finally:
        os.close(fd)
    if len(data) > limit:
        raise BadFileError(f"{path} holds more than {limit} bytes; at most {limit} are read")
    return data


def read_text(path, limit: int | None = None) -> str:
    """:func:`read_regular` decoded as UTF-8 (undecodable bytes replaced)."""
    return read_regular(path, limit).decode("utf-8", errors="replace")


_STRING = re.compile(r'"(?:[^"\\]|\\.)*"')
_BRACKETS = re.compile(r"[\[\]{}]")


def _too_deep(text: str, max_depth: int) -> bool:
    """True if brackets outside strings nest deeper than ``max_depth`` (a scan, no recursion)."""
    depth = 0
    for match in _BRACKETS.finditer(_STRING.sub("", text)):
        depth += 1 if match.group() in "[{" else -1
        if depth > max_depth:
            return True
    return False


def _parse_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"number {text[:20]} is not a finite number (beyond the float range)")
    return value


def _parse_int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_SIZE["json_int_digits"]:
        raise ValueError(f"integer of {len(text)} digits; at most {MAX_SIZE['json_int_digits']} are read")
    return int(text)


def _refuse_constant(name: str):
    raise ValueError(f"{name} is not a finite number")


def parse_json(text, what: str = "JSON"):
    """``json.loads(text)`` that refuses, with a ValueError naming ``what``: nesting deeper than
    ``MAX_SIZE["json_depth"]`` (checked before parsing: never a RecursionError), ``NaN``/``Infinity``,
    numbers beyond the float range (``1e400``) and integers of more than ``MAX_SIZE["json_int_digits"]``
    digits."""
    if isinstance(text, (bytes, bytearray)):
        text = bytes(text).decode("utf-8", errors="replace")
    depth = MAX_SIZE["json_depth"]
    if _too_deep(text, depth):
        raise ValueError(f"{what} nests deeper than {depth} levels; at most {depth} are read")
    try:
        return json.loads(text, parse_float=_parse_float, parse_int=_parse_int, parse_constant=_refuse_constant)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError is a ValueError
        raise ValueError(f"{what} is not JSON: {exc}") from None


def _decoded(data: bytes, what: str) -> str:
    """``data`` as UTF-8 text, or a ValueError saying ``what`` is a binary file (where, and what is read)."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(
            f"{what} is not a text file (byte {exc.start} is not UTF-8); a TOML or JSON file of UTF-8 text is read"
        ) from None
    if "\x00" in text:
        raise ValueError(f"{what} is not a text file (it holds NUL bytes); a TOML or JSON file of UTF-8 text is read")
    return text


def parse_toml(text, what: str = "TOML") -> dict:
    """``tomllib.loads(text)`` that refuses, with a ValueError naming ``what``: undecodable (binary) bytes,
    invalid TOML (tomllib's reason and line), a value nested deeper than ``MAX_SIZE["json_depth"]`` (an inline
    table or array nested 5000 deep exhausts tomllib's recursion: refused, never a RecursionError) and
    non-finite numbers (``inf``, ``nan``: no setting of ctxctrl takes them)."""
    if isinstance(text, (bytes, bytearray)):
        text = _decoded(bytes(text), what)
    try:
        table = tomllib.loads(text, parse_float=_parse_float)
    except RecursionError:
        raise ValueError(
            f"{what} nests deeper than {MAX_SIZE['json_depth']} levels (tables or lists); at most "
            f"{MAX_SIZE['json_depth']} are read"
        ) from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{what} is not valid TOML: {str(exc)[:200]}") from None
    except ValueError as exc:  # _parse_float: inf, nan
        raise ValueError(f"{what}: {exc}; a setting takes a finite number") from None
    return check_depth(table, what)


def read_config(path, what: str = "config file", formats=(".toml", ".json"), holds: str = "settings") -> dict:
    """A user's config file as a dict: TOML (``.toml``) or JSON (any other suffix, when ``.json`` is in
    ``formats``), read as :func:`read_regular` reads (at most ``MAX_SIZE["config_bytes"]``, a regular file)
    and parsed by :func:`parse_toml` or :func:`parse_json`; every refusal a ValueError (FileNotFoundError for
    a missing file) naming ``what`` and ``path``. A file holding anything but a table (of ``holds``, e.g.
    "training settings") is refused too."""
    path = Path(path)
    named = f"{what} {path}"
    try:
        data = read_regular(path, MAX_SIZE["config_bytes"])
    except FileNotFoundError:
        raise FileNotFoundError(f"{named} does not exist") from None
    except BadFileError as exc:
        raise ValueError(f"{what}: {exc}") from None
    toml = path.suffix == ".toml" or ".json" not in formats
    text = _decoded(data, named)
    loaded = parse_toml(text, named) if toml else parse_json(text, named)
    if not isinstance(loaded, dict):
        raise ValueError(f"{named} must hold a table of {holds} (a JSON object); got {type(loaded).__name__}")
    return loaded


def parse_value(text: str, what: str = "value"):
    """A value given on a command line (``--set key=value``): JSON if it is JSON, else the text itself (a class
    name, ``1,2``), with :func:`parse_json`'s bounds (nesting, ``1e400``, ``NaN``, over-long integers) refused
    with a ValueError naming ``what``, never a RecursionError."""
    depth = MAX_SIZE["json_depth"]
    if _too_deep(text, depth):
        raise ValueError(f"{what} nests deeper than {depth} levels; at most {depth} are read")
    try:
        return json.loads(text, parse_float=_parse_float, parse_int=_parse_int, parse_constant=_refuse_constant)
    except json.JSONDecodeError:
        return text
    except (ValueError, RecursionError) as exc:
        raise ValueError(f"{what}: {exc}") from None


def read_json(path, limit: int | None = None):
    """:func:`parse_json` of the regular file ``path`` (:func:`read_regular`)."""
    return parse_json(read_regular(path, limit), what=str(path))


def json_lines(path, limit: int | None = None):
    """The JSON objects of a JSONL file, one a line, as a list; lines that are cut, garbled, longer than
    ``MAX_SIZE["log_line_bytes"]``, too deep, non-finite or not objects are skipped. The file is read as
    :func:`read_regular` reads (default limit ``MAX_SIZE["log_bytes"]``); a missing file gives []."""
    try:
        data = read_regular(path, MAX_SIZE["log_bytes"] if limit is None else limit)
    except FileNotFoundError:
        return []
    out = []
    max_line = MAX_SIZE["log_line_bytes"]
    for raw in data.split(b"\n"):
        if not raw.strip() or len(raw) > max_line:
            continue
        try:
            value = parse_json(raw.decode("utf-8"))
        except (ValueError, UnicodeDecodeError):
            continue
        if isinstance(value, dict):
            out.append(value)
    return out
