"""Background training runs: launch, watch, stop, and the checkpoints they leave behind.

A run is a folder ``runs/<name>/`` written by ``python -m ctxctrl train --out runs/<name>``:
``log.jsonl`` (one JSON event a line), ``ckpt.pt`` (resumable state), ``controller.pt`` (deployable
weights) and, from this module, ``run.json`` (the command and when it started) and ``output.log`` (the
process's stdout and stderr). Everything about a run is on disk, so a dashboard page that reloads, or a
second browser tab, sees the same state.

One training at a time. The lock is ``runs/.training.lock``: it holds the owner's PID and run name, and
the *proof* of ownership is an exclusive ``flock`` on that file, taken by the launcher and inherited by the
training process. The kernel releases it when the process exits, however it exits (SIGKILL included), so a
lock left behind by a dead process never blocks a launch, and two launches racing each other cannot both
win: exactly one ``flock`` succeeds. A trainer started from a shell takes the same lock with
:func:`training_lock`; one that does not (no ``run.json``, log still changing) is still seen as training.

Processes start from an argument list (never a shell) in their own session; run names are confined to the
runs folder (no separators, no ``..``, no hidden names).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterable, Mapping, Sequence

from ..core.safe_io import atomic_write_text, read_json, read_tail
from ..core.validation import MAX_SIZE, check_int
from .config import STAGE_NAMES, load_config  # the trainer's own config checks (config imports nothing of runs)
from .run_folder import (
    CHECKPOINTS_DIR,
    CONTROLLER_NAME,
    END_EVENTS,
    LOCK_FD_ENV,
    LOCK_NAME,
    LOG_NAME,
    OUTPUT_NAME,
    RUN_FILE,
    RUNS_DIR,
    STAGE_END,
    TrainingBusyError,
    busy_error,
    exclusive_lock,
    lock_held,
    read_lock,
    write_lock,
    read_log,
    event_iter,
    checkpoints_dir,
    runs_dir,
    training_lock,
)
from ..controllers.contextual import load_model
from .. import plants

__all__ = [
    "RUNS_DIR",
    "CHECKPOINTS_DIR",
    "LOCK_NAME",
    "TrainingBusyError",
    "Run",
    "Checkpoint",
    "runs_dir",
    "checkpoints_dir",
    "validate_run_name",
    "run_path",
    "default_run_name",
    "train_command",
    "launch",
    "run_status",
    "list_runs",
    "current_run",
    "active_run",
    "stop",
    "read_log",
    "list_checkpoints",
    "training_lock",
    "LOCK_FD_ENV",
    "ACTIVE_WINDOW_S",
    "Progress",
    "PACE_WINDOW",
    "progress_of",
]

_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
_KEY_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_.]*")
_TERMINAL = dict(zip(END_EVENTS, ("done", "stopped", "failed")))  #: end event -> run state
ACTIVE_WINDOW_S = 60.0  #: a run not started here, unfinished, whose log changed this recently, is taken as training
_CHILDREN: dict[int, tuple] = {}  # pid -> (Popen, run folder) this interpreter started, reaped by poll()


def validate_run_name(name) -> str:
    """Return ``name`` if it is a safe run name, else raise ValueError saying what is allowed.

    Allowed: 1-64 characters from letters, digits, ``_``, ``-`` and ``.``, starting with a letter or digit,
    without ``..``; so a run folder is always a direct child of the runs folder.
    """
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name) or ".." in name:
        raise ValueError(
            f"run name {name!r} is not allowed: use 1-64 letters, digits, '_', '-' or '.', "
            "starting with a letter or digit, without '..' or '/'"
        )
    return name


def run_path(name, root=None) -> Path:
    """Folder of run ``name`` inside the runs folder (checked to stay inside it)."""
    base = runs_dir(root)
    path = base / validate_run_name(name)
    if path.resolve().parent != base.resolve():
        raise ValueError(f"run name {name!r} would leave the runs folder {base}")
    return path


def default_run_name() -> str:
    """A fresh name from the current time, e.g. ``run-20250101-120000``."""
    return datetime.now().strftime("run-%Y%m%d-%H%M%S")


def train_command(
    out,
    *,
    stages=None,
    max_iters=None,
    batch_size=None,
    init=None,
    config=None,
    overrides: Mapping[str, object] | Iterable[str] | None = None,
) -> list[str]:
    """Argument list of ``python -m ctxctrl train`` for a run writing to ``out``.

    Long because the numpydoc docstring documents every flag; the body maps each argument to its flag in one
    straight line.

    Parameters
    ----------
    out : path
        Run folder.
    stages : int or sequence of int, optional
        ``--stages``: curriculum stage(s) to train, increasing, from 1 to 4.
    max_iters : int, optional
        ``--max-iters``: iterations per stage, >= 1.
    batch_size : int, optional
        ``--batch-size``: episodes per iteration, >= 1.
    init : path, optional
        ``--init``: checkpoint to start from; must be a valid controller or training checkpoint. Its
        architecture (``model.*`` settings) is passed on, except the ``model.*`` keys ``overrides`` sets.
    config : path, optional
        ``--config``: a config file; must be an existing file.
    overrides : mapping or iterable of "key=value", optional
        ``--set key=value`` settings of the training config.

    Raises
    ------
    ValueError
        For a bad option or a setting the trainer's config (:func:`ctxctrl.training.config.load_config`) refuses.
    """
    argv = [sys.executable, "-m", "ctxctrl", "train", "--out", str(out)]
    if config is not None:
        if not Path(config).is_file():
            raise ValueError(f"config file {config} does not exist")
        argv += ["--config", str(config)]
    if stages is not None:
        chosen = list(stages) if isinstance(stages, (list, tuple)) else [stages]
        chosen = [int(s) if isinstance(s, str) and s.strip().isdigit() else s for s in chosen]
        if (
            not chosen
            or any(isinstance(s, bool) or not isinstance(s, int) or s not in STAGE_NAMES for s in chosen)
            or chosen != sorted(set(chosen))
        ):
            raise ValueError(f"stages must be increasing curriculum stages from {sorted(STAGE_NAMES)}; got {stages!r}")
        argv += ["--stages", ",".join(map(str, chosen))]
    if max_iters is not None:
        argv += ["--max-iters", str(check_int("iterations", max_iters))]
    if batch_size is not None:
        argv += ["--batch-size", str(check_int("batch size", batch_size, 1, MAX_SIZE["batch_size"]))]
    if init is not None:
        if not Path(init).is_file():
            raise ValueError(f"initial checkpoint {init} does not exist; choose one of the listed checkpoints")
        argv += ["--init", str(init)]
    items = (
        overrides.items()
        if isinstance(overrides, Mapping)
        else (tuple(s.split("=", 1)) if isinstance(s, str) and "=" in s else (s, None) for s in overrides or ())
    )
    settings = []
    for key, value in items:
        if not isinstance(key, str) or not _KEY_RE.fullmatch(key) or value is None:
            raise ValueError(f"setting {key!r} is not of the form key=value with a dotted name as key")
        text = str(value)
        if "\n" in text or "\x00" in text:
            raise ValueError(f"setting {key!r} holds a line break or NUL character")
        settings.append(f"{key}={text}")
        argv += ["--set", f"{key}={text}"]
    if init is not None:  # fine-tuning keeps the initial checkpoint's architecture, unless a setting says otherwise
        try:
            arch = load_model(init)[0].config.to_dict()
        except (FileNotFoundError, ValueError) as exc:
            raise ValueError(f"initial checkpoint: {exc}") from None
        given = {item.split("=", 1)[0] for item in settings}
        for key, value in arch.items():
            if f"model.{key}" not in given:
                settings.append(f"model.{key}={json.dumps(value)}")
                argv += ["--set", settings[-1]]
    try:  # the trainer's own checks, now rather than in a background process that fails later
        load_config(config, settings)
    except FileNotFoundError as exc:
        raise ValueError(str(exc)) from None
    return argv


# ---------------------------------------------------------------------------------------------- the lock
def current_run(root=None) -> str | None:
    """Name of the run that holds the training lock now, or None when no training is going on."""
    _reap()
    if not lock_held(root):
        return None
    return read_lock(root).get("run") or "?"


def active_run(root=None) -> str | None:
    """Name of the run training now: the lock's holder, else one training outside the dashboard, else None."""
    held = current_run(root)
    if held is not None:
        return held
    return next((r.name for r in list_runs(root) if r.external), None)


# ---------------------------------------------------------------------------------------------- processes
def _reap(wait_s: float = 0.0, folder_of: Path | None = None) -> None:
    """Collect the exit codes of finished children into their ``run.json``.

    ``wait_s`` waits that long for the child of run folder ``folder_of`` (one that released the lock is exiting).
    """
    for pid, (proc, folder) in list(_CHILDREN.items()):
        try:
            code = proc.wait(wait_s) if wait_s and folder == folder_of else proc.poll()
        except subprocess.TimeoutExpired:
            code = None
        if code is not None:
            _CHILDREN.pop(pid, None)
            _update_run_file(folder, returncode=code)


def _write_json_atomic(path: Path, data: dict) -> None:
    atomic_write_text(path, json.dumps(data, indent=1))


def _update_run_file(folder: Path, **changes) -> None:
    if not (folder / RUN_FILE).exists():
        return
    try:
        data = read_json(folder / RUN_FILE)
        if not isinstance(data, dict):
            return
        data.update(changes)
        _write_json_atomic(folder / RUN_FILE, data)
    except (OSError, ValueError):
        pass


def launch(
    name,
    *,
    root=None,
    command: Sequence[str] | None = None,
    lock_wait_s: float = 0.5,
    env: Mapping[str, str] | None = None,
    **options,
) -> "Run":
    """Start a training run in the background and return its status.

    Parameters
    ----------
    name : str
        Run name (see :func:`validate_run_name`); an existing run of that name resumes from its ``ckpt.pt``.
    root : path, optional
        Runs folder (default :func:`runs_dir`).
    command : sequence of str, optional
        Argument list to run instead of :func:`train_command` (tests use a tiny fake trainer). The string
        ``{out}`` in it is replaced by the run folder.
    lock_wait_s : float
        How long to wait for the lock before refusing [s].
    env : mapping, optional
        Extra environment variables for the process.
    **options
        Keyword arguments of :func:`train_command` (``stages``, ``max_iters``, ``batch_size``, ``init``,
        ``config``, ``overrides``).

    Raises
    ------
    TrainingBusyError
        When another training run is going on (its name and PID are in the message).
    ValueError
        For a bad run name or option.
    PermissionError
        When the runs folder cannot be written.
    """
    folder = run_path(name, root)
    argv = list(command) if command is not None else train_command(folder, **options)
    argv = [str(a).replace("{out}", str(folder)) for a in argv]
    with exclusive_lock(root, lock_wait_s) as fd:  # closed after: the child keeps its inherited copy
        for other in list_runs(root):  # one started from a shell that does not take the lock
            if other.external:
                raise busy_error(name=other.name, age_s=other.log_age_s)
        folder.mkdir(exist_ok=True)
        now = datetime.now(timezone.utc)
        started = now.isoformat(timespec="seconds")
        _write_json_atomic(
            folder / RUN_FILE,
            {
                "name": name,
                "argv": argv,
                "started": started,
                "started_unix": now.timestamp(),
                "pid": None,
                "returncode": None,
            },
        )
        child_env = dict(os.environ, PYTHONUNBUFFERED="1", **{LOCK_FD_ENV: str(fd)}, **(env or {}))
        with open(folder / OUTPUT_NAME, "ab") as out:
            proc = subprocess.Popen(
                argv,
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                env=child_env,
                start_new_session=True,
                pass_fds=(fd,),
                close_fds=True,
            )
        _CHILDREN[proc.pid] = (proc, folder)
        _update_run_file(folder, pid=proc.pid)
        write_lock(fd, {"pid": proc.pid, "run": name, "started": started, "launcher_pid": os.getpid()})
    return run_status(name, root)


def stop(name, root=None, kill: bool = False) -> bool:
    """Ask run ``name`` to stop (SIGTERM: it saves a checkpoint and exits), or SIGKILL it with ``kill``.

    Returns True if a signal was sent, False if that run is not going on.
    """
    validate_run_name(name)
    if current_run(root) != name:
        return False
    pid = read_lock(root).get("pid")
    if not isinstance(pid, int) or pid <= 1:
        return False
    try:
        os.killpg(pid, signal.SIGKILL if kill else signal.SIGTERM)  # its own session: pgid == pid
    except ProcessLookupError:
        return False
    except PermissionError:
        os.kill(pid, signal.SIGKILL if kill else signal.SIGTERM)
    return True


# ---------------------------------------------------------------------------------------------- status
@dataclass(frozen=True)
class Run:
    """What is known about one run, read from its folder."""

    name: str
    path: Path
    state: str  #: "running", "done", "stopped", "failed", "interrupted" or "unreadable"
    pid: int | None = None  #: process id while running
    started: str | None = None  #: ISO time of the launch
    returncode: int | None = None
    events: tuple = field(default=(), repr=False)  #: the log's events
    external: bool = False  #: training, but started outside the dashboard (no PID known, no stop here)
    log_age_s: float | None = None  #: seconds since the log was last written
    problem: str | None = None  #: why an "unreadable" folder cannot be a run (a symlink, a bad name …)

    @property
    def running(self) -> bool:
        return self.state == "running"

    @property
    def label(self) -> str:
        """What a run picker shows: the name and the state, e.g. ``"walk1 (stopped, not validated)"``."""
        extra = ", not validated" if self.state == "stopped" and not self.validated else ""
        return f"{self.name} ({self.state}{extra})"

    @property
    def validated(self) -> bool:
        """False when the run was stopped before any validation (its controller.pt holds unvalidated weights)."""
        stopped = next((e for e in reversed(self.events) if e.get("event") == "stopped"), None)
        if stopped is not None and self.state == "stopped":
            return stopped.get("validated") is not False
        return any(e.get("event") in ("val", STAGE_END) for e in self.events)

    def progress(self) -> "Progress":
        """Where the run is, from its log: one :class:`Progress` (see :func:`progress_of`)."""
        return progress_of(self.events, running=self.running)

    @property
    def config(self) -> dict:
        """The training config from the log's "start" event (empty before it is written)."""
        start = next((e for e in self.events if e.get("event") == "start"), {})
        return start.get("config", {}) if isinstance(start.get("config"), dict) else {}

    @property
    def message(self) -> str:
        """One line on the run's state, with the error message of a failed run."""
        if self.state == "failed":
            err = next((e for e in reversed(self.events) if e.get("event") == "error"), None)
            text = err.get("message") if err else None
            return f"failed: {text or self.output_tail(1) or f'exit code {self.returncode}'}"
        if self.state == "interrupted":
            return "interrupted (the process ended without finishing); launch it again to resume"
        if self.state == "unreadable":
            return f"not a readable run: {self.problem}"
        if self.state == "stopped":
            last = self.last_iteration
            at = f" at iteration {last}" if last is not None else " before its first iteration"
            if self.checkpoint is None:
                return f"stopped{at}; it left no controller.pt"
            what = (
                "its best validated weights"
                if self.validated
                else f"the weights of iteration {last or 0}, never validated"
            )
            return f"stopped{at}; controller.pt holds {what} and is selectable in the sidebar"
        if self.external:
            return (
                f"running outside the dashboard (log written {self.log_age_s:.0f} s ago); stop it where it was started"
            )
        last = self.last_iteration
        return f"{self.state}" + (f", iteration {last}" if last is not None else "")

    @property
    def last_iteration(self) -> int | None:
        its = [e["iter"] for e in self.events if e.get("event") == "iter" and isinstance(e.get("iter"), int)]
        return its[-1] if its else None

    @property
    def checkpoint(self) -> Path | None:
        """The deployable ``controller.pt`` once the run is no longer going on, else None."""
        if self.problem is not None:
            return None
        path = self.path / CONTROLLER_NAME
        return path if not self.running and path.is_file() else None

    def output_tail(self, lines: int = 20) -> str:
        """Last lines of the process's stdout/stderr."""
        try:
            text = read_tail(self.path / OUTPUT_NAME).decode("utf-8", errors="replace")
        except (OSError, ValueError):
            return ""
        return "\n".join(text.replace("\r", "\n").strip().splitlines()[-lines:])

    def _frame(self, kind: str, columns: dict):
        import pandas as pd

        rows = [{label: e.get(key) for key, label in columns.items()} for e in self.events if e.get("event") == kind]
        return pd.DataFrame(rows, columns=list(columns.values())).apply(pd.to_numeric, errors="coerce")

    def iterations(self):
        """Training curve: one row per "iter" event."""
        return self._frame(
            "iter",
            {
                "iter": "iteration",
                "stage": "stage",
                "loss": "loss",
                "lr": "lr",
                "grad_norm": "grad norm",
                "episodes_per_s": "episodes/s",
                "elapsed_s": "elapsed [s]",
            },
        )

    def validations(self):
        """Validation curve: one row per "val" event (M-RMSE in %)."""
        return self._frame(
            "val",
            {
                "iter": "iteration",
                "stage": "stage",
                "val_m_rmse": "median M-RMSE [%]",
                "val_m_rmse_mean": "mean M-RMSE [%]",
            },
        )

    def figure(self):
        """Plotly figure: training loss (log scale) and validation M-RMSE (the class's output unit) against iteration.

        Before the first validation the lower panel says when it comes instead of drawing empty axes.
        """
        from plotly.subplots import make_subplots

        it, val = self.iterations(), self.validations()
        progress = self.progress()
        fig = make_subplots(
            rows=2,
            cols=1,
            shared_xaxes=True,
            vertical_spacing=0.08,
            subplot_titles=("training loss", f"validation M-RMSE [{progress.unit or 'output unit'}]"),
        )
        fig.add_scatter(x=it["iteration"], y=it["loss"], name="loss", mode="lines", row=1, col=1)
        fig.add_scatter(
            x=val["iteration"], y=val["median M-RMSE [%]"], name="median M-RMSE [%]", mode="lines+markers", row=2, col=1
        )
        fig.add_scatter(
            x=val["iteration"],
            y=val["mean M-RMSE [%]"],
            name="mean M-RMSE [%]",
            mode="lines+markers",
            line=dict(dash="dot"),
            row=2,
            col=1,
        )
        fig.update_yaxes(type="log", row=1, col=1)
        if val.empty:
            when = f"at iteration {progress.val_every}" if progress.val_every else "later"
            fig.add_annotation(
                text=f"no validation yet: the first comes {when}",
                showarrow=False,
                xref="x2 domain",
                yref="y2 domain",
                x=0.5,
                y=0.5,
                row=2,
                col=1,
            )
            fig.update_yaxes(showticklabels=False, showgrid=False, zeroline=False, row=2, col=1)
        if progress.planned:
            fig.update_xaxes(range=[0, max(progress.planned, progress.iteration) + 0.5])
        if max(progress.planned or 0, progress.iteration or 0, len(it)) <= 12:
            fig.update_xaxes(dtick=1)  # whole iterations (a 3-iteration run's axis read 0.5, 1.5, 2.5)
        fig.update_xaxes(title_text="iteration", row=2, col=1)
        fig.update_layout(height=520, margin=dict(l=60, r=20, t=40, b=40), title=f"run {self.name}")
        return fig


PACE_WINDOW = 20  #: iterations the pace (and so the time left) is averaged over, rounded up to whole validation periods


@dataclass(frozen=True)
class Progress:
    """Where a run is, every figure from its log's latest "iter" event and the pace of the iterations before it:
    for the Training page's metrics, its progress bar and their caption, which therefore always agree.

    The pace is the wall-clock time of the last :data:`PACE_WINDOW` iterations (rounded up to whole validation
    periods, so the window always holds as many validations as it moves) divided by their number: validations
    and checkpoints count, as they take the run's time too; a process's set-up (the gap between a "start" or
    "resume" event and its first iteration) does not.
    """

    iteration: int  #: iterations done over the run's stages (0 before the first), the latest "iter" event's
    planned: int | None  #: iterations planned over the run's stages (a stage may end earlier, at its tolerance)
    stage: int | None = None  #: curriculum stage of that iteration
    stage_iteration: int | None = None  #: iterations done in that stage
    stage_planned: int | None = None  #: that stage's iteration budget
    loss: float | None = None  #: training loss of that iteration
    validation: float | None = None  #: median validation M-RMSE of the latest "val" event up to it (output unit)
    validation_iteration: int | None = None  #: the iteration that validation was of
    unit: str = ""  #: the run's class's output unit (of :attr:`validation`), "" when the log does not name the class
    seconds_per_iteration: float | None = None  #: mean wall-clock time per iteration over the window [s]
    window: int = 0  #: iterations the pace was taken over
    episodes_per_s: float | None = None  #: of that iteration
    eta_s: float | None = None  #: time left at that pace while running, else None [s]
    val_every: int | None = None  #: validation period [iterations]

    @property
    def fraction(self) -> float:
        """Share of the planned iterations done, in [0, 1] (0 when nothing is planned)."""
        return min(1.0, self.iteration / self.planned) if self.planned else 0.0

    @property
    def count(self) -> str:
        """``"24 of 200"`` (``"24"`` when nothing is planned): the iteration as the metric and the bar show it."""
        return f"{self.iteration}" + (f" of {self.planned}" if self.planned else "")

    def describe(self) -> str:
        """One line, e.g. ``"iteration 24 of 200 · loss 0.0123 · validation M-RMSE 0.236 % at iteration 20 ·
        1.9 s per iteration (last 20) · 10.5 episodes/s · about 5.1 min left"``; a run of several stages also
        names the stage's own count (``"stage 2: 24 of 200"``)."""
        parts = [f"iteration {self.count}"]
        if self.stage is not None and self.stage_iteration is not None and self.stage_iteration != self.iteration:
            parts.append(
                f"stage {self.stage}: {self.stage_iteration}"
                + (f" of {self.stage_planned}" if self.stage_planned else "")
            )
        if self.loss is not None:
            parts.append(f"loss {self.loss:.4g}")
        if self.validation is not None:
            parts.append(
                f"validation M-RMSE {self.validation:.4g}{' ' + self.unit if self.unit else ''}"
                f" at iteration {self.validation_iteration}"
            )
        if self.seconds_per_iteration is not None:
            parts.append(f"{self.seconds_per_iteration:.2g} s per iteration (last {self.window})")
        if self.episodes_per_s is not None:
            parts.append(f"{self.episodes_per_s:.3g} episodes/s")
        if self.eta_s is not None:
            parts.append(
                f"about {self.eta_s / 60:.1f} min left" if self.eta_s >= 90 else f"about {self.eta_s:.0f} s left"
            )
        return " · ".join(parts)


def _number(value) -> float | None:
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None


def _pace(events, val_every: int | None) -> tuple[float | None, int]:
    """Mean seconds per iteration over the last window of iterations (see :class:`Progress`), and the window.

    The clock is the events' wall-clock ``"time"``; a log whose iterations lack it (a foreign trainer) uses their
    ``"elapsed_s"`` (training time only) instead. Intervals across a "start" or "resume" event are left out.
    """
    window = PACE_WINDOW if not val_every else -(-PACE_WINDOW // val_every) * val_every
    iters = [e for e in events if e.get("event") == "iter"]
    clock = "time" if iters and all(_number(e.get("time")) is not None for e in iters) else "elapsed_s"
    steps, last = [], None  # (iterations, seconds) between consecutive iterations of one process
    for e in events:
        if e.get("event") in ("start", "resume"):
            last = None
        elif e.get("event") == "iter":
            it, t = event_iter(e), _number(e.get(clock))
            if it is None or t is None:
                continue
            if last is not None and it > last[0] and t >= last[1]:
                steps.append((it - last[0], t - last[1]))
            last = (it, t)
    done = seconds = 0.0
    for n, dt in reversed(steps):
        if done >= window:
            break
        done, seconds = done + n, seconds + dt
    return (seconds / done, int(done)) if done else (None, 0)


def progress_of(events, running: bool = True) -> Progress:
    """The :class:`Progress` of a run from its log's events (as :func:`read_log` returns them).

    ``running``: whether the run is going on (only then is a time left given).
    """
    start = next((e for e in reversed(events) if e.get("event") == "start"), {})
    cfg = start.get("config") if isinstance(start.get("config"), dict) else {}
    stages, chosen = cfg.get("stages"), cfg.get("run_stages")

    def budget(stage) -> int | None:
        try:
            return int(stages[int(stage) - 1]["max_iters"])
        except (KeyError, IndexError, TypeError, ValueError):
            return None

    planned = None
    if isinstance(stages, list) and isinstance(chosen, list):
        budgets = [budget(s) for s in chosen]
        planned = sum(budgets) if budgets and None not in budgets else None
    val_every = cfg.get("val_every") if isinstance(cfg.get("val_every"), int) and cfg["val_every"] > 0 else None
    last = next((e for e in reversed(events) if e.get("event") == "iter" and event_iter(e) is not None), None)
    if last is None:
        return Progress(0, planned, val_every=val_every, unit=_unit(cfg))
    iteration = event_iter(last)
    val = next(
        (
            e
            for e in reversed(events)
            if e.get("event") == "val"
            and event_iter(e, iteration + 1) <= iteration
            and _number(e.get("val_m_rmse")) is not None
        ),
        None,
    )
    pace, window = _pace(events, val_every)
    stage = last.get("stage") if isinstance(last.get("stage"), int) else None
    eta = max(0, planned - iteration) * pace if running and planned is not None and pace is not None else None
    return Progress(
        iteration=iteration,
        planned=planned,
        stage=stage,
        stage_iteration=event_iter({"iter": last.get("stage_iter")}),
        stage_planned=budget(stage) if stage is not None else None,
        loss=_number(last.get("loss")),
        validation=None if val is None else _number(val["val_m_rmse"]),
        validation_iteration=None if val is None else event_iter(val),
        unit=_unit(cfg),
        seconds_per_iteration=pace,
        window=window,
        episodes_per_s=_number(last.get("episodes_per_s")),
        eta_s=eta,
        val_every=val_every,
    )


def _unit(cfg: dict) -> str:
    """The output unit of the registered class a run's config names ("" for none: a log never makes this process
    run a user's plant file)."""

    name = cfg.get("plant")
    # justified: a run folder's config names its class (text on disk); a registered one is resolved for its unit
    return plants.get(name).output.unit if isinstance(name, str) and name in plants.names() else ""


def run_status(name, root=None) -> Run:
    """Status of run ``name`` from its folder; raises ValueError when there is no such run."""
    return _status(name, root, current_run(root))


def _status(name, root, holder: str | None) -> Run:
    """:func:`run_status` with the lock's holder already known (one lock probe for a whole listing)."""
    if (runs_dir(root) / validate_run_name(name)).is_symlink():
        raise ValueError(
            f"{runs_dir(root) / name} is a symbolic link; a run folder must be a real folder inside {runs_dir(root)}"
        )
    folder = run_path(name, root)
    if not folder.is_dir():
        raise ValueError(f"there is no run named {name!r} in {runs_dir(root)}")
    running = holder == name  # probed before reading the log: a run ending meanwhile has logged its end
    if not running:
        _reap(wait_s=0.5, folder_of=folder)  # a child that released the lock is exiting: get its exit code
    try:
        info = read_json(folder / RUN_FILE)
        info = info if isinstance(info, dict) else {}
    except FileNotFoundError:
        info = {}
    except (OSError, ValueError) as exc:  # a FIFO, a link, garbage: this run is listed with its problem
        raise ValueError(f"{RUN_FILE}: {exc}") from None
    events = _events(folder / LOG_NAME)
    returncode = _whole(info.get("returncode"), None)
    try:
        age = time.time() - (folder / LOG_NAME).stat().st_mtime
    except OSError:
        age = None
    external = False
    if running:
        state, pid = "running", read_lock(root).get("pid")
    else:
        pid = None
        last = _end_event(events)
        if last is not None:
            state = _TERMINAL[last]
        elif isinstance(returncode, int) and returncode > 0 and _launched_here(info, events):
            state = "failed"  # exited with an error before logging one (a signal, < 0, is an interruption)
        elif not _launched_here(info, events) and age is not None and age < ACTIVE_WINDOW_S:
            state, external = "running", True  # e.g. `ctxctrl train` from a shell, without the lock
        else:
            state = "interrupted"
    started = info.get("started") if isinstance(info.get("started"), str) else None
    return Run(
        name=name,
        path=folder,
        state=state,
        pid=_whole(pid, 1),
        started=started,
        returncode=returncode,
        events=events,
        external=external,
        log_age_s=age,
    )


def _whole(value, low):
    """``value`` if it is an int (not a bool) >= ``low`` (any int with ``low`` None), else None: a run file's
    numbers are checked before they are shown or used."""
    if isinstance(value, bool) or not isinstance(value, int) or (low is not None and value < low):
        return None
    return value


_LOG_CACHE: dict = {}  # path -> ((mtime_ns, size), events): a page rerun re-reads only logs that changed


def _events(path: Path) -> tuple:
    """The log's events as a tuple, re-read only when the file's modification time or size changed."""
    try:
        st = path.stat()
    except OSError:
        return ()
    stamp = (st.st_mtime_ns, st.st_size)
    hit = _LOG_CACHE.get(path)
    if hit is not None and hit[0] == stamp:
        return hit[1]
    events = tuple(read_log(path))
    if len(_LOG_CACHE) > 256:
        _LOG_CACHE.clear()
    _LOG_CACHE[path] = (stamp, events)
    return events


def _end_event(events) -> str | None:
    """The kind of the last "done" / "stopped" / "error" event if the run did nothing after it, else None.

    A run resumed after an end logs on (iterations, a new "start"); only "checkpoint" lines may follow an end.
    """
    for e in reversed(events):
        kind = e.get("event")
        if kind in _TERMINAL:
            return kind
        if kind != "checkpoint":
            return None
    return None


def _launched_here(info: dict, events) -> bool:
    """True if the latest start in the log belongs to the launch recorded in ``run.json`` (by :func:`launch`)."""
    started = info.get("started_unix")
    if not isinstance(started, (int, float)):
        return False
    starts = [e.get("time") for e in events if e.get("event") == "start" and isinstance(e.get("time"), (int, float))]
    return not starts or starts[-1] >= started - 1.0


def list_runs(root=None) -> list[Run]:
    """All runs in the runs folder, newest first.

    The training lock is probed once for the whole list, never waited on. A folder that cannot be a run (a
    symbolic link, a name outside the rules, one that cannot be read) is listed as state "unreadable" with
    its :attr:`Run.problem`, so one bad entry never hides the others.
    """
    base = runs_dir(root)
    try:
        entries = [p for p in base.iterdir() if not p.name.startswith(".") and (p.is_dir() or p.is_symlink())]
    except OSError:
        return []
    holder = current_run(root)

    def mtime(p):
        try:
            return p.lstat().st_mtime
        except OSError:
            return 0.0

    out = []
    for p in sorted(entries, key=mtime, reverse=True):
        try:
            out.append(_status(p.name, root, holder))
        except (OSError, ValueError) as exc:
            out.append(Run(name=p.name, path=p, state="unreadable", problem=str(exc)))
    return out


@dataclass(frozen=True)
class Checkpoint:
    """A selectable controller checkpoint."""

    label: str  #: what a user sees, e.g. "shipped: contextual" or "run: run-2025... (done)"
    path: Path  #: the ``controller.pt`` file
    source: str  #: "shipped" or "run"


def list_checkpoints(checkpoints_root=None, runs_root=None, listed: Sequence[Run] | None = None) -> list[Checkpoint]:
    """Shipped checkpoints (``checkpoints/**/controller.pt``) then those of runs no longer going on.

    ``listed``: the runs as :func:`list_runs` just returned them (saves reading the runs folder again).
    """
    out = []
    ship = checkpoints_dir(checkpoints_root)
    if ship.is_dir():
        for path in sorted(ship.rglob(CONTROLLER_NAME)):
            rel = path.parent.relative_to(ship)
            out.append(Checkpoint(f"shipped: {rel.as_posix() if str(rel) != '.' else 'default'}", path, "shipped"))
    for run in list_runs(runs_root) if listed is None else listed:
        if run.checkpoint is not None:
            out.append(Checkpoint(f"run: {run.label}", run.checkpoint, "run"))
    return out
