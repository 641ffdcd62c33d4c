"""The evaluation folder (``ctxctrl evaluate --out``): its file names, how one run is written, how it is read.

Layout: per section a prefix (:data:`SECTION_PREFIX`) and its files ``<prefix>.json``,
``<prefix>_summary.csv``, ``<prefix>_episodes.csv``, ``<prefix>_identification.csv`` (identified NMPC only)
and ``<prefix>.html``; :data:`SUMMARY` (markdown of every section) and :data:`INDEX` (arguments, files and
markdown per section) describe the folder as a whole.

Writing (:func:`writing`) never destroys what was there, and never touches what it did not write:

0. ``--out`` must be new, empty, or a folder holding only this layout's files (:func:`check_out`, called
   before any work and again under the lock just before the swap): a folder with anything else in it (a
   project root, a home folder, ``.git``, any dot-entry, a sub-folder, a link) is refused, since the swap
   replaces the folder as a whole; so is ``.``, an empty name, the working folder or one of its parents,
   and anything in the shipped checkpoints folder. A folder belongs to one plant class (:func:`folder_plants`:
   the index's ``"plant"``, else the class its section files record): a run of another class is refused, its
   sections would replace that class's or mix units in :data:`SUMMARY`;
1. a lock file beside the folder (``.<name>.lock``, ``flock``) admits one writer at a time; a second one is
   refused at once with :class:`EvaluationFolderBusy`;
2. the run is written into a fresh staging folder beside ``--out`` (``.<name>.staging-*``) that starts as a
   copy of the old folder minus the files of the sections being rewritten;
3. only when every file is written, the staging folder is swapped in with one atomic
   ``renameat2(RENAME_EXCHANGE)`` (or, where the file system lacks it, two renames with a backup that the
   next writer restores if a kill fell between them).

A run that fails or is killed before the swap leaves ``--out`` byte for byte as it was.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import fcntl
import json
import os
import shutil
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from ..core.safe_io import (
    atomic_write_text,
    check_target,
    make_folder,
    fsync_dir,
    ordinary_permissions,
    read_json,
    read_text,
)

__all__ = [
    "SECTION_PREFIX",
    "FILE_SUFFIXES",
    "SUMMARY",
    "INDEX",
    "EvaluationFolderBusy",
    "StagedEvaluation",
    "writing",
    "read_index",
    "section_files",
    "check_out",
    "own_files",
    "folder_plants",
]

#: Section of ``ctxctrl evaluate`` -> prefix of its files.
SECTION_PREFIX = {
    "paper": "paper_protocol",
    "paper-sd": "paper_protocol_sd",
    "noise-free": "noise_free",
    "robustness": "robustness",
    "noise-sweep": "noise_sweep",
    "long-run": "long_run",
    "disturbances": "disturbances",
}
SUMMARY = "summary.md"  #: markdown of every section, in the order of the index
FIXED_PID = "fixed_pid.json"  #: the fixed PID gains a class without committed ones was tuned to (pid-fixed)
#: {"plant": class name, "args": ..., "sections": {section: {kind: path, "wall_s": s, "markdown": text}}}
INDEX = "index.json"
#: Kind of a result file -> its name after the prefix (the one table, also :mod:`ctxctrl.evaluation.results`' ``save``).
FILE_SUFFIXES = {
    "json": ".json",
    "summary_csv": "_summary.csv",
    "episodes_csv": "_episodes.csv",
    "identification_csv": "_identification.csv",
    "html": ".html",
}


class EvaluationFolderBusy(OSError):
    """Another process is writing into the same evaluation folder."""


def section_files(section: str) -> dict[str, str]:
    """File names a section may write, by kind (``"json"``, ``"summary_csv"``, ...)."""
    prefix = SECTION_PREFIX[section]
    return {kind: prefix + suffix for kind, suffix in FILE_SUFFIXES.items()}


def read_index(folder) -> dict:
    """The folder's index as ``{"plant": str or None, "plant_fingerprint": dict or None, "args": dict,
    "sections": {name: dict}}``; empty parts when the index is missing, unreadable or malformed (a reader never
    fails on a bad index, it just knows less). ``"plant"`` is None in an index written before it was recorded
    (see :func:`folder_plants`), ``"plant_fingerprint"`` (:func:`ctxctrl.plants.fingerprint`) likewise."""
    try:
        data = read_json(Path(folder) / INDEX)
    except (OSError, ValueError):  # missing, a FIFO or link, too large, too deep, not JSON
        data = None
    if not isinstance(data, dict):
        return {"plant": None, "plant_fingerprint": None, "args": {}, "sections": {}}
    plant = data.get("plant") if isinstance(data.get("plant"), str) else None
    fingerprint = data.get("plant_fingerprint") if isinstance(data.get("plant_fingerprint"), dict) else None
    args = data.get("args") if isinstance(data.get("args"), dict) else {}
    sections = data.get("sections") if isinstance(data.get("sections"), dict) else {}
    sections = {k: v for k, v in sections.items() if isinstance(v, dict)}
    return {"plant": plant, "plant_fingerprint": fingerprint, "args": args, "sections": sections}


def folder_plants(folder) -> set[str]:
    """The plant classes whose results an evaluation folder holds: the index's ``"plant"`` where it records
    one, else (a folder written before the index recorded it) the ``"plant"`` each section's ``.json``
    records in its settings. Empty for a missing or empty folder, or one that records no class."""
    folder = Path(folder)
    index = read_index(folder)
    if index["plant"] is not None:
        return {index["plant"]}
    found = set()
    names = {Path(str(e.get("json", ""))).name for e in index["sections"].values()}
    names |= {section_files(s)["json"] for s in SECTION_PREFIX}
    for name in sorted(n for n in names if n):
        try:
            data = read_json(folder / name)
        except (OSError, ValueError):  # missing, a link, too large, not JSON: it records nothing
            continue
        settings = data.get("settings") if isinstance(data, dict) else None
        if isinstance(settings, dict) and isinstance(settings.get("plant"), str):
            found.add(settings["plant"])
    return found


@dataclass
class StagedEvaluation:
    """A run being written: files go into ``path`` (the staging folder); ``out`` is where they will land."""

    path: Path  #: staging folder (write here)
    out: Path  #: the evaluation folder it replaces on success
    index: dict  #: the index being built (starts as the old folder's, minus the rewritten sections)

    def set_args(self, args: dict) -> None:
        """Record the command's arguments in the index."""
        self.index["args"] = dict(args)

    def final_path(self, staged) -> Path:
        """Where a file written into the staging folder will be once the run is swapped in."""
        return self.out / Path(staged).relative_to(self.path)

    def add_section(self, section: str, paths: dict, markdown: str, wall_s: float) -> None:
        """Record a written section (``paths`` as returned by ``save`` into :attr:`path`)."""
        entry = {kind: str(self.final_path(p)) for kind, p in paths.items()}
        self.index["sections"][section] = entry | {"wall_s": round(float(wall_s), 1), "markdown": markdown}

    def write_summary(self) -> None:
        """Write :data:`SUMMARY` and :data:`INDEX` from the sections recorded so far (:func:`writing` calls
        it after the body, before the swap)."""
        order = [s for s in SECTION_PREFIX if s in self.index["sections"]]
        order += [s for s in self.index["sections"] if s not in order]
        texts = [f"## {s}\n\n{self.index['sections'][s].get('markdown', '(no summary recorded)')}\n" for s in order]
        atomic_write_text(self.path / SUMMARY, "\n".join(texts))
        atomic_write_text(self.path / INDEX, json.dumps(self.index, indent=1, default=str, ensure_ascii=False))


def _summary_sections(folder: Path) -> dict[str, str]:
    """Markdown per section from an old :data:`SUMMARY` (``## <section>`` headers); {} if unreadable."""
    try:
        text = read_text(folder / SUMMARY)
    except (OSError, ValueError):
        return {}
    out = {}
    for chunk in ("\n" + text).split("\n## ")[1:]:
        name, _, body = chunk.partition("\n")
        out[name.strip()] = body.strip("\n")
    return out


def own_files(folder) -> set[str]:
    """Names an evaluation folder of this layout may hold: :data:`SUMMARY`, :data:`INDEX`, :data:`FIXED_PID`,
    every section's file names and those its index records."""
    names = {SUMMARY, INDEX, FIXED_PID} | {n for s in SECTION_PREFIX for n in section_files(s).values()}
    for entry in read_index(folder)["sections"].values():
        names |= {Path(str(p)).name for k, p in entry.items() if k in FILE_SUFFIXES}
    return names


def check_out(out, plant: str | None = None) -> Path:
    """``out`` as a Path if ``ctxctrl evaluate`` may write it, else ValueError saying why and what to do.

    Allowed: a folder that does not exist yet, an empty one, or one holding only regular files of this
    layout (:func:`own_files`) of the same plant class. Refused: an empty name or ``.``; the working folder
    or one of its parents; a symbolic link; a path through a file; a folder holding anything else
    (dot-entries such as ``.git`` included), since a run replaces the whole folder; anything in the shipped
    checkpoints folder; with ``plant`` (the run's class name), a folder holding results of another class
    (:func:`folder_plants`). Without ``plant`` (None) the folder's class is not checked: no class is assumed.
    """
    if not isinstance(out, (str, os.PathLike)) or not str(out).strip() or Path(out).name in ("", ".", ".."):
        raise ValueError(f"--out {str(out)!r} is not a folder name: give a new folder, e.g. results/evaluate")
    out = Path(out)
    for parent in [out, *out.parents]:
        if parent.exists() and not parent.is_dir():
            raise ValueError(f"output folder {out}: {parent} exists and is not a folder; pick another --out")
    if out.is_symlink():
        raise ValueError(f"output folder {out} is a symbolic link; give the real folder as --out")
    real, cwd = Path(os.path.realpath(out)), Path(os.getcwd()).resolve()
    if real == cwd or real in cwd.parents or real == Path.home().resolve():
        raise ValueError(
            f"--out {out} is the working folder, one of its parents or the home folder; an "
            "evaluation replaces its whole folder: give a new sub-folder, e.g. results/evaluate"
        )
    check_target(out, folder=True)  # never in the shipped checkpoints
    if not out.is_dir():
        return out
    own = own_files(out)
    try:
        foreign = sorted(
            e.name
            for e in os.scandir(out)
            if e.name not in own or e.name.startswith(".") or not e.is_file(follow_symlinks=False)
        )
    except OSError as exc:
        raise ValueError(f"output folder {out} cannot be read: {exc.strerror}") from None
    if foreign:
        shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
        raise ValueError(
            f"output folder {out} holds entries `ctxctrl evaluate` did not write ({shown}); a run "
            f"replaces the whole folder, so it writes only into a new or empty folder or one of "
            f"its own evaluations: pick another --out, e.g. {out / 'evaluate'}"
        )
    if plant is not None:
        held = folder_plants(out)
        if held and held != {plant}:
            raise ValueError(
                f"output folder {out} holds an evaluation of the {' and '.join(sorted(held))} class, this run "
                f"is of the {plant} class: its sections would replace that class's results or sit beside them "
                f"in one {SUMMARY} (other units). Pick another --out, e.g. {out.parent / plant}, or evaluate "
                f"the {' or '.join(sorted(held))} class into {out}; nothing was written"
            )
    return out


def _lock(out: Path):
    lock_path = out.parent / f".{out.name}.lock"
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise EvaluationFolderBusy(
            f"another `ctxctrl evaluate` is writing into {out} (lock {lock_path} is "
            "held); wait for it to finish or pick another --out"
        ) from None
    return fd


def _backup(out: Path) -> Path:
    return out.parent / f".{out.name}.previous"


def _recover(out: Path) -> None:
    """Under the lock: restore a backup a killed swap left behind, remove stale staging folders."""
    backup = _backup(out)
    if backup.is_dir():
        if not out.exists():
            os.rename(backup, out)
        else:
            shutil.rmtree(backup, ignore_errors=True)
    for stale in out.parent.glob(f".{out.name}.staging-*"):
        shutil.rmtree(stale, ignore_errors=True)


def _copy_old(out: Path, staging: Path, drop: set[str]) -> None:
    if not out.is_dir():
        return
    for item in out.iterdir():  # only this layout's regular files: check_out refused anything else
        if item.name not in drop:
            shutil.copy2(item, staging / item.name, follow_symlinks=False)


_RENAME_EXCHANGE = 2
_libc = None


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux ``renameat2``); False where the system cannot."""
    global _libc
    if _libc is None:
        _libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    fn = getattr(_libc, "renameat2", None)
    if fn is None:
        return False
    at_fdcwd = -100
    rc = fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), _RENAME_EXCHANGE)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, f"cannot swap {a} and {b}: {os.strerror(err)}")


def _swap_in(staging: Path, out: Path) -> None:
    fsync_dir(staging)
    if not out.exists():
        os.rename(staging, out)
    elif _exchange(staging, out):
        shutil.rmtree(staging)  # now holds the previous run
    else:
        backup = _backup(out)
        os.rename(out, backup)
        os.rename(staging, out)
        shutil.rmtree(backup)
    fsync_dir(out.parent)


@contextmanager
def writing(out, sections, plant: str | None = None):
    """Write one evaluation run into ``out`` safely; yields a :class:`StagedEvaluation`.

    Parameters
    ----------
    out : path
        The evaluation folder (created if missing, with its parents).
    sections : iterable of str
        Sections this run rewrites (keys of :data:`SECTION_PREFIX`); their old files are not carried over,
        every other section's files are.
    plant : str, optional
        The run's plant class name: a folder holding another class's results is refused
        (:func:`check_out`), and the index records it. None: not checked; the index keeps the class the folder holds
        (no class is assumed).

    Raises
    ------
    EvaluationFolderBusy
        Another writer holds the folder's lock.
    ValueError
        ``out`` is refused by :func:`check_out` (a file on its path, a link, ``.``, a folder holding
        entries this layout does not write or another class's results, the shipped checkpoints).
    """
    out = check_out(out, plant)
    make_folder(out.parent)
    fd = _lock(out)
    staging = None
    try:
        _recover(out)
        old = read_index(out)
        sections = list(sections)
        drop = {SUMMARY, INDEX}
        for s in sections:
            drop |= set(section_files(s).values())
            drop |= {Path(p).name for k, p in old["sections"].get(s, {}).items() if k in FILE_SUFFIXES}
        staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.staging-", dir=out.parent))
        ordinary_permissions(staging, folder=True)  # it becomes the output folder
        _copy_old(out, staging, drop)
        kept = {k: dict(v) for k, v in old["sections"].items() if k not in sections}
        old_text = _summary_sections(out)
        for k, v in kept.items():
            v.setdefault("markdown", old_text.get(k, "(no summary recorded)"))
        held = folder_plants(out) if plant is None else {plant}
        index = {"plant": next(iter(held)) if len(held) == 1 else None, "args": old["args"], "sections": kept}
        index["plant_fingerprint"] = old["plant_fingerprint"]  # the caller compares it with the class now
        staged = StagedEvaluation(staging, out, index)
        yield staged
        staged.write_summary()
        check_out(out, plant)  # again, just before the swap: nothing foreign appeared meanwhile
        _swap_in(staging, out)
        staging = None
    finally:
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
        os.close(fd)
