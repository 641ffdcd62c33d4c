"""The ``ctxctrl train`` command: its arguments, the wall-clock budget's reading, the relaunch under torchrun with
several ranks (:func:`train_argv` gives the ranks the same command line), and the run of the trainer
(:class:`~ctxctrl.training.train.Trainer`) with its stage summary printed.

The edge: ``--plant`` is resolved into its class once here, and the settings into a checked
:class:`~ctxctrl.training.config.TrainConfig` (:func:`~ctxctrl.training.config.load_config`) before any rank starts.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import torch

from .. import plants as _plants
from ..core.validation import MAX_SIZE, check_int, check_number
from ..training.config import BUDGET_MAX_ITERS, MAX_BUDGET_S, load_config
from ..training.run_folder import CONTROLLER_NAME, TrainingBusyError, check_run_folder, training_lock
from ..training.train import Trainer, TrainingDiverged, dist_rank_world, format_metric, local_rank

__all__ = ["configure_parser", "parse_budget", "train_argv", "run"]


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--out",
        required=True,
        help="run folder. New or empty: a run starts there. Holding a ckpt.pt: that run is resumed "
        "exactly where it stopped, with the same settings and --stages (a finished run reports "
        "done). Holding run files but no ckpt.pt (e.g. a controller.pt): refused unless --force. "
        "checkpoints/ is never written",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="train from scratch into a folder that holds run files (with or without a ckpt.pt): "
        "they are first moved, as one unit, into <out>/replaced-<UTC time>/ (said on stderr)",
    )
    p.add_argument(
        "--resume-with-changes",
        action="store_true",
        help="resume a run although settings differ from its own (the changes are recorded in the "
        "log's resume event); without it such a resume is refused, naming the settings",
    )
    p.add_argument("--config", help="TOML or JSON file of training settings (see TrainConfig)")
    p.add_argument(
        "--plant",
        help="plant class to train on (`ctxctrl plants` lists them; default the config's, else `plants.DEFAULT`)",
    )
    p.add_argument("--stages", help="comma-separated curriculum stages to train, e.g. 3 or 1,2,3,4")
    p.add_argument("--max-iters", type=int, help="iteration budget of every selected stage")
    p.add_argument("--batch-size", type=int, help="episodes per iteration (and rank)")
    p.add_argument("--init", help="start from this controller or training checkpoint's weights")
    p.add_argument("--device", choices=["cpu", "cuda"], help="where to train (default: config's, cpu)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a setting, e.g. model.n_layer=4 or stages.3.tolerance=0.1 (repeatable)",
    )
    p.add_argument(
        "--budget",
        help="wall-clock budget of the run, e.g. 60min, 1.5h, 900s (a bare number: minutes): the stages share it "
        "(stage_shares), each ending when its share is spent, its tolerance met or 5 validations bring no new best; "
        "the budget recipe's settings (ctxctrl.training.config.BUDGET_RECIPE) under the config's and --set's",
    )
    p.add_argument(
        "--ranks",
        type=int,
        help="training processes (torchrun ranks, one thread each; default 1, with --budget one per core up to 2)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def parse_budget(text) -> float:
    """Seconds of a budget written as ``60min``, ``1.5h``, ``900s`` or a bare number of minutes; ValueError naming
    ``--budget`` and the forms allowed otherwise."""
    units = {"s": 1.0, "sec": 1.0, "m": 60.0, "min": 60.0, "h": 3600.0, "": 60.0}
    raw = str(text).strip().lower()
    number = raw.rstrip("abcdefghijklmnopqrstuvwxyz").strip()
    unit = raw[len(number) :].strip() if number else raw
    try:
        value = float(number)
    except ValueError:
        value = math.nan
    if unit not in units or not math.isfinite(value) or value <= 0:
        raise ValueError(f"--budget must be a positive duration such as 60min, 1.5h or 900s; got {text!r}")
    return check_number("--budget (seconds)", value * units[unit], 0.0, MAX_BUDGET_S, low_open=True)


def train_argv(args) -> list[str]:
    """The ``ctxctrl train`` command line (from ``train`` on) that gives the parsed ``args`` again: each option of
    :func:`configure_parser` whose value is not its default, flags as flags, ``--set`` once per item."""
    parser = argparse.ArgumentParser(add_help=False)
    configure_parser(parser)
    argv = ["train"]
    for action in parser._actions:
        option, value = action.option_strings[-1], getattr(args, action.dest, action.default)
        if value is None or value == action.default:
            continue
        if action.nargs == 0:  # a flag (store_true)
            argv.append(option)
        elif isinstance(value, list):  # --set, once per item
            for item in value:
                argv += [option, str(item)]
        else:
            argv += [option, str(value)]
    return argv


def _relaunch_ranks(args, ranks: int) -> int | None:
    """Run the ``ctxctrl train`` command of the parsed ``args`` (:func:`train_argv`) again under torchrun with
    ``ranks`` processes, and its exit status; None where it is not to be (already a rank, or one rank asked)."""
    if ranks <= 1 or "WORLD_SIZE" in os.environ:
        return None
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={ranks}"]
    command += ["-m", "ctxctrl", *train_argv(args)]
    print(f"ctxctrl train: {ranks} ranks (torchrun), one thread each", file=sys.stderr, flush=True)
    return subprocess.run(command, env={**os.environ, "OMP_NUM_THREADS": "1"}).returncode


def run(args) -> int:
    budget_s = None if getattr(args, "budget", None) is None else parse_budget(args.budget)
    ranks = getattr(args, "ranks", None)
    if ranks is not None:
        check_int("--ranks (training processes)", ranks, 1, MAX_SIZE["workers"])
    elif budget_s is not None:
        ranks = min(2, os.cpu_count() or 1)
    overrides = list(args.set)
    plant = _plants.get(args.plant) if getattr(args, "plant", None) else None  # the edge: --plant, once
    if args.stages is not None:  # "" is refused by TrainConfig, not read as "all stages"
        overrides.append(f"run_stages={json.dumps(args.stages)}")  # TrainConfig parses and checks "1,2"
    if args.batch_size is not None:
        overrides.append(f"batch_size={args.batch_size}")
    if args.device:
        overrides.append(f"device={json.dumps(args.device)}")
    check_run_folder(args.out, force=args.force)  # before the fixed-PID gains of the budget's start are written there
    # the config checked, and a class's on-demand fixed-PID gains tuned, once, before the ranks start: they and a
    # resume read the gains from the run folder
    config = load_config(args.config, overrides, budget_s=budget_s, plant=plant, gains_folder=args.out)
    code = _relaunch_ranks(args, ranks or 1)
    if code is not None:
        return code
    if budget_s is not None and os.environ.get("RANK", "0") == "0":  # rank 0 alone (before the process group)
        plan = ", ".join(f"stage {s} ends by {config.deadline_s(s) / 60:.1f} min" for s in config.run_stages)
        print(f"ctxctrl train: budget {budget_s / 60:.1f} min: {plan}", file=sys.stderr, flush=True)
    if args.max_iters is not None:
        check_int("--max-iters", args.max_iters, 1, BUDGET_MAX_ITERS)
        for s in config.run_stages:
            config.stages[s - 1].max_iters = args.max_iters
    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    if distributed:
        import torch.distributed as dist

        dist.init_process_group(backend="nccl" if config.device == "cuda" else "gloo")
    if config.device == "cuda":
        if not torch.cuda.is_available():
            raise ValueError("device 'cuda' requested but no CUDA device is available; use --device cpu")
        torch.cuda.set_device(local_rank())

    rank, _ = dist_rank_world()
    check_run_folder(args.out, force=args.force)  # before the lock file appears beside it
    try:
        # one training at a time per runs folder (rank 0 holds the lock for the whole distributed run)
        with training_lock(args.out) if rank == 0 else contextlib.nullcontext():
            trainer = Trainer(
                config,
                args.out,
                init=args.init,
                force=args.force,
                allow_changes=getattr(args, "resume_with_changes", False),
                progress=not args.quiet and not os.environ.get("CTXCTRL_QUIET"),
            )
            for sig in (signal.SIGTERM, signal.SIGINT):  # Ctrl-C saves and stops like a stop request
                signal.signal(sig, trainer.request_stop)
            state = trainer.train()
    except TrainingBusyError as exc:
        print(f"ctxctrl train: refused: {exc}", file=sys.stderr)
        return 3
    except TrainingDiverged as exc:
        print(f"ctxctrl train: {exc}", file=sys.stderr)
        return 1
    finally:
        if distributed:
            import torch.distributed as dist

            dist.destroy_process_group()
    if trainer.is_main:
        for rec in state.stages:
            print(
                f"stage {rec['stage']}: {rec['iters']} iterations, {rec['wall_s'] / 60:.1f} min, "
                f"validation M-RMSE {format_metric(rec['val_m_rmse'])} {config.plant_class.output.unit} "
                f"({rec['reason']})"
            )
        controller = Path(args.out) / CONTROLLER_NAME
        print(
            f"{'stopped' if not state.done else 'done'} at iteration {state.iter}; "
            + (f"controller: {controller}" if controller.is_file() else "no controller saved")
        )
    return 0
