"""The run folder: its file names, its event names, the JSONL log (writer and defensive reader), the lock, and which
folders training may write into (:func:`check_run_folder`; :func:`set_aside` moves a replaced run's files aside).

One owner for the layout of a training run folder, imported by :mod:`ctxctrl.training.train` (which writes it),
:mod:`ctxctrl.training.jobs` (which launches and lists runs), :mod:`ctxctrl.evaluation.reproduce` and the dashboard
(which read it). Files of a run folder:

- :data:`CKPT_NAME` ``ckpt.pt``: the full training state (resumable), atomic;
- :data:`CONTROLLER_NAME` ``controller.pt``: deployable weights of the best validation;
- :data:`LOG_NAME` ``log.jsonl``: one JSON event a line (:data:`EVENTS`), appended and flushed;
- :data:`CONFIG_NAME` ``config.json`` and :data:`STAGES_NAME` ``stages.json`` (Table 3);
- :data:`RUN_FILE` ``run.json`` and :data:`OUTPUT_NAME` ``output.log``, written by a dashboard launch.

The training lock (:func:`training_lock`, ``<runs folder>/.training.lock``) admits one training at a time
per runs folder; a descriptor inherited through :data:`LOCK_FD_ENV` is honoured only once it is verified to
be that very lock file and to hold its ``flock``.

Every file here is written through :mod:`ctxctrl.core.safe_io` (never through a link, atomic or appended with
``O_NOFOLLOW``) and read back defensively: only regular files (a FIFO named ``log.jsonl`` never hangs a
reader), bounded in size, line length and JSON nesting, non-finite numbers refused
(:func:`~ctxctrl.core.safe_io.json_lines`). This module imports only :mod:`ctxctrl.core` of ctxctrl, so it
can be imported from anywhere.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import stat
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

from ..core.paths import shipped_checkpoints_dir
from ..core.safe_io import (
    append_text,
    atomic_write_text,
    check_target,
    fsync_dir,
    json_lines,
    make_folder,
    read_json,
)

__all__ = [
    "CKPT_NAME",
    "CONTROLLER_NAME",
    "LOG_NAME",
    "CONFIG_NAME",
    "STAGES_NAME",
    "RUN_FILE",
    "OUTPUT_NAME",
    "LOCK_NAME",
    "LOCK_FD_ENV",
    "RUNS_DIR",
    "CHECKPOINTS_DIR",
    "checkpoints_dir",
    "STAGE_END",
    "EVENTS",
    "END_EVENTS",
    "RUN_MARKERS",
    "runs_dir",
    "read_log",
    "JsonlLog",
    "event_iter",
    "TrainingBusyError",
    "training_lock",
    "lock_path",
    "lock_held",
    "read_lock",
    "write_lock",
    "try_flock",
    "busy_error",
    "exclusive_lock",
    "inherited_lock",
    "check_run_files",
    "check_run_folder",
    "stopped_before_first_checkpoint",
    "set_aside",
]

RUNS_DIR = "runs"  #: default runs folder, relative to the working directory (env CTXCTRL_RUNS)
CHECKPOINTS_DIR = "checkpoints"  #: shipped checkpoints, relative to the project root (env CTXCTRL_CHECKPOINTS)
CKPT_NAME = "ckpt.pt"  #: full training state, resumable
CONTROLLER_NAME = "controller.pt"  #: deployable controller weights
LOG_NAME = "log.jsonl"  #: the training log, one JSON event a line
CONFIG_NAME = "config.json"  #: the run's training config
STAGES_NAME = "stages.json"  #: one record per finished curriculum stage (Table 3)
RUN_FILE = "run.json"  #: the launch (command, start time, exit code), written by ctxctrl.training.jobs
OUTPUT_NAME = "output.log"  #: stdout and stderr of a launched trainer
LOCK_NAME = ".training.lock"  #: lock file inside the runs folder
LOCK_FD_ENV = "CTXCTRL_TRAINING_LOCK_FD"  #: set for a launched trainer: the inherited fd holding the lock
#: Event names of the log: "start", "resume", "iter", "val", "checkpoint", "stage_end", "rollback", and the
#: ends of a run, :data:`END_EVENTS`.
STAGE_END = "stage_end"  #: the event of a finished curriculum stage (its Table 3 record: stage, iters, wall_s, ...)
EVENTS = ("start", "resume", "iter", "val", "checkpoint", STAGE_END, "rollback", "done", "stopped", "error")
END_EVENTS = ("done", "stopped", "error")  #: events that end a run (a resumed run goes on after them)
#: Files whose presence says a folder holds (or held) a training run.
RUN_MARKERS = (CKPT_NAME, CONTROLLER_NAME, LOG_NAME, STAGES_NAME, CONFIG_NAME)


def checkpoints_dir(root=None) -> Path:
    """Folder the dashboard lists checkpoints from: ``root``, else ``$CTXCTRL_CHECKPOINTS``, else the shipped
    one (:func:`~ctxctrl.core.paths.shipped_checkpoints_dir`). Only for listing: what is never written is
    the shipped folder itself, whatever this says (:mod:`ctxctrl.core.safe_io`)."""
    if root is not None:
        return Path(root)
    if "CTXCTRL_CHECKPOINTS" in os.environ:
        return Path(os.environ["CTXCTRL_CHECKPOINTS"])
    return shipped_checkpoints_dir()


def runs_dir(root=None) -> Path:
    """The runs folder: ``root``, else ``$CTXCTRL_RUNS``, else ``./runs``."""
    return Path(root if root is not None else os.environ.get("CTXCTRL_RUNS", RUNS_DIR))


def check_run_files(out) -> None:
    """Refuse, before the first write, a run folder whose files a resumed training could not replace: each of
    :data:`RUN_MARKERS` present in ``out`` must be a regular file (not a link, a FIFO or a folder; see
    :func:`~ctxctrl.core.safe_io.check_target`). A resume rewrites the log first and the config, checkpoint and
    controller after it, so a linked ``config.json`` found only at its own write would leave the log
    rewritten. ValueError naming the file and what to do."""
    out = Path(out)
    for name in RUN_MARKERS:
        if os.path.lexists(out / name):
            try:
                check_target(out / name)
            except ValueError as exc:
                raise ValueError(
                    f"{exc}; nothing was written: a run's files are written in place on resume, so "
                    f"replace {out / name} with a regular file, or pass --force to train from scratch (the "
                    f"run's files, links as links, are first moved into {out}/replaced-<time>/)"
                ) from None


def event_iter(event: dict, default=None):
    """The event's ``"iter"`` if it is a whole number >= 0, else ``default`` (a string, null, float or
    negative number in a hand-edited or foreign log is not an iteration)."""
    value = event.get("iter")
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        return default
    return value


def read_log(path) -> list[dict]:
    """Events of a JSONL training log; a cut, garbled, over-long, too deeply nested or non-finite line (a
    killed writer, a foreign file) is skipped, never fatal, and so is an event whose ``"event"`` is not a
    string. A missing log gives []; a log that is not a regular file (a FIFO, a link) or is larger than
    ``MAX_SIZE["log_bytes"]`` raises :class:`~ctxctrl.core.safe_io.BadFileError` (a ValueError) naming it."""
    return [e for e in json_lines(path) if isinstance(e.get("event", ""), str)]


def check_run_folder(out, force: bool = False) -> None:
    """Refuse to train into a folder this trainer did not create.

    A folder with a ``ckpt.pt`` is resumed. A new or empty folder is trained into. A folder holding other
    run files (``controller.pt``, ``log.jsonl``, ``stages.json``, ``config.json``) but no ``ckpt.pt`` (a
    shipped controller, a run whose checkpoint was deleted) is refused unless ``force``, which trains from
    scratch, first moving them aside (:func:`set_aside`). The shipped checkpoints folder (and anything
    inside it, by real path, whatever ``CTXCTRL_CHECKPOINTS`` says) and a link are refused always.
    A run to resume whose files are links or not regular files is refused before anything is written
    (:func:`~ctxctrl.training.run_folder.check_run_files`).

    Raises
    ------
    ValueError
        Naming the folder, what is in it and what to do instead.
    """
    out = Path(out)
    try:
        check_target(out, folder=True)  # the shipped checkpoints (by real path, whatever the environment)
    except ValueError as exc:
        raise ValueError(
            f"{exc}; training never writes there: train into runs/<name> and start from it with --init"
        ) from None
    if not out.is_dir():
        return
    if (out / CKPT_NAME).exists():
        if not force:  # a resume rewrites the log, config and checkpoint in place: each checked before the first
            check_run_files(out)
        return
    found = [name for name in RUN_MARKERS if name != CKPT_NAME and (out / name).exists()]
    if found and not force and not stopped_before_first_checkpoint(out):
        raise ValueError(
            f"{out} holds {', '.join(found)} but no {CKPT_NAME}: it is not a run this trainer can "
            f"resume; training there would replace them. Pick a new --out, start from its "
            f"controller with --init {out / CONTROLLER_NAME}, or pass --force to train from scratch "
            "and overwrite"
        )


def stopped_before_first_checkpoint(out) -> bool:
    """Whether ``out`` holds only the start of a run of this trainer that stopped before its first checkpoint
    (killed during start-up or its first iterations): a ``config.json`` and a ``log.jsonl`` whose events
    (if any line of it is whole) start with the run's start and include no checkpoint. Nothing of such a run is
    worth keeping: training there starts it again (its files moved aside first)."""
    out = Path(out)
    present = {name for name in RUN_MARKERS if os.path.lexists(out / name)}
    if not present or not present <= {CONFIG_NAME, LOG_NAME} or LOG_NAME not in present:
        return False
    try:
        events = read_log(out / LOG_NAME)
    except (OSError, ValueError):
        return False
    return (not events or events[0].get("event") == "start") and not any(
        e.get("event") in ("checkpoint", STAGE_END, "done") for e in events
    )


def set_aside(out: Path) -> Path | None:
    """Move a folder's run files (:data:`RUN_MARKERS`) into ``out/replaced-<UTC time>/`` as one unit: they
    are gathered in a hidden staging folder that is renamed once complete (a kill meanwhile leaves every
    file in ``out`` or in that staging folder, none lost). Returns the new folder, None if nothing moved."""
    found = [name for name in RUN_MARKERS if os.path.lexists(out / name)]
    if not found:
        return None
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    staging = Path(tempfile.mkdtemp(prefix=f".replaced-{stamp}-", dir=out))
    for name in found:
        os.rename(out / name, staging / name)
    target = out / f"replaced-{stamp}"
    n = 1
    while os.path.lexists(target):
        n += 1
        target = out / f"replaced-{stamp}-{n}"
    os.rename(staging, target)
    fsync_dir(out)
    return target


class JsonlLog:
    """Append-only JSONL log, one flushed line per event, for other processes to follow."""

    def __init__(self, path: Path):
        self.path = path

    def truncate_after(self, iteration: int) -> None:
        """Keep the events up to ``iteration`` (used on resume: later ones will be recomputed exactly).

        An earlier run's end ("stopped", "done", "error") is dropped too: the run goes on, and says so again
        when it ends.
        """
        keep = [
            e
            for e in read_log(self.path)  # a line without a valid "iter" is not this writer's: dropped
            if event_iter(e, iteration + 1) <= iteration and e.get("event") not in END_EVENTS
        ]
        atomic_write_text(self.path, "".join(json.dumps(e) + "\n" for e in keep))

    def write(self, event: str, **data) -> None:
        """Append one event line (never through a link, see :func:`~ctxctrl.core.safe_io.append_text`)."""
        append_text(self.path, json.dumps({"event": event, "time": time.time(), **data}) + "\n")


class TrainingBusyError(RuntimeError):
    """A training run is already going on; only one at a time is allowed."""


def lock_path(root=None) -> Path:
    """The training lock file of a runs folder."""
    return runs_dir(root) / LOCK_NAME


def try_flock(fd: int, mode: int, wait_s: float) -> bool:
    """``flock(fd, mode)``, retried for up to ``wait_s`` seconds; False if it stayed held."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            fcntl.flock(fd, mode | fcntl.LOCK_NB)
            return True
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.02)


def read_lock(root=None) -> dict:
    """What the lock's holder wrote into it (``pid``, ``run``, ``started``); {} if unreadable."""
    try:
        data = read_json(lock_path(root))
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def lock_held(root=None) -> bool:
    """True while some process holds the training lock: one shared ``LOCK_NB`` probe that never waits (a
    listing of many runs probes once per run while a training holds the lock); the training lock itself
    (:func:`training_lock`) still waits its ``lock_wait_s``."""
    path = lock_path(root)
    if not path.exists():
        return False
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError:
        return False
    try:
        if try_flock(fd, fcntl.LOCK_SH, 0.0):  # one attempt, no retry
            fcntl.flock(fd, fcntl.LOCK_UN)
            return False
        return True
    finally:
        os.close(fd)


@contextlib.contextmanager
def exclusive_lock(root=None, lock_wait_s: float = 0.5):
    """The open descriptor of the runs folder's training lock, held exclusively inside the block (closed
    after it: the lock goes with it unless a child process inherited the descriptor). The one way in for
    :func:`training_lock` and :func:`ctxctrl.training.jobs.launch`.

    Raises TrainingBusyError when another process still holds the lock after ``lock_wait_s`` seconds, and
    PermissionError when the runs folder or its lock file cannot be written.
    """
    base = runs_dir(root)
    try:
        make_folder(base)
        fd = os.open(lock_path(root), os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC, 0o644)
    except OSError as exc:
        raise PermissionError(
            f"cannot write the runs folder {base}: {exc.strerror}; choose a writable folder (CTXCTRL_RUNS)"
        ) from exc
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise PermissionError(f"the training lock {lock_path(root)} is not a regular file; remove it")
    try:
        if not try_flock(fd, fcntl.LOCK_EX, lock_wait_s):
            raise busy_error(root)
        yield fd
    finally:
        os.close(fd)


@contextlib.contextmanager
def training_lock(out, lock_wait_s: float = 0.5):
    """Hold the training lock of ``out``'s runs folder while a trainer runs in this process.

    For ``ctxctrl train``: a trainer started by :func:`launch` already holds it (inherited, see
    :data:`LOCK_FD_ENV`) and this is a no-op; one started from a shell takes it here, so the dashboard
    refuses a second training meanwhile, and is itself refused (TrainingBusyError) while another runs.
    """
    out = Path(out)
    root = out.resolve().parent
    if inherited_lock(root, out.name):
        yield
        return
    with exclusive_lock(root, lock_wait_s) as fd:
        write_lock(
            fd,
            {"pid": os.getpid(), "run": out.name, "started": datetime.now(timezone.utc).isoformat(timespec="seconds")},
        )
        yield


def inherited_lock(root, run: str = "?") -> bool:
    """True if this process holds the training lock of runs folder ``root`` through the descriptor named
    by :data:`LOCK_FD_ENV`: it must be open on that very lock file (same device and inode, a regular file)
    and hold its exclusive ``flock`` (taking it now if no one else holds it). A descriptor of another file,
    of another folder's lock, or of a lock someone else holds does not count: the caller takes the lock
    itself, and is refused while another training holds it."""
    inherited = os.environ.get(LOCK_FD_ENV, "")
    if not inherited.isdigit():
        return False
    fd = int(inherited)
    try:
        held, there = os.fstat(fd), os.lstat(lock_path(root))
    except OSError:
        return False
    if not stat.S_ISREG(held.st_mode) or (held.st_dev, held.st_ino) != (there.st_dev, there.st_ino):
        return False
    try:
        if not try_flock(fd, fcntl.LOCK_EX, 0.0):  # a no-op where this descriptor holds it already
            return False
    except OSError:
        return False
    if read_lock(root).get("pid") != os.getpid():
        write_lock(
            fd, {"pid": os.getpid(), "run": run, "started": datetime.now(timezone.utc).isoformat(timespec="seconds")}
        )
    return True


def busy_error(root=None, name: str | None = None, age_s: float | None = None) -> TrainingBusyError:
    """The refusal of a second training: who holds the lock, or which run trains outside the dashboard."""
    if name is not None:
        return TrainingBusyError(
            f"run {name!r} is training outside the dashboard (its log was written {age_s:.0f} s ago); only one "
            "training at a time — wait for it to finish or stop it where it was started"
        )
    owner = read_lock(root)
    return TrainingBusyError(
        f"a training run is already going on: {owner.get('run', '?')!r} (PID {owner.get('pid', '?')}, "
        f"started {owner.get('started', '?')}); only one training at a time — stop it or wait for it to finish"
    )


def write_lock(fd: int, data: dict) -> None:
    """Replace the lock file's content (who holds it) through its open descriptor."""
    os.ftruncate(fd, 0)
    os.pwrite(fd, json.dumps(data).encode(), 0)
