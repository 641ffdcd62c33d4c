"""Command line: ``ctxctrl <command> ...``; each command lives in the module that does the work.

A command module provides ``configure_parser(parser)`` and ``run(args) -> int``. Errors meant for the user
(:class:`ValueError` and :class:`OSError` such as a missing file or an unwritable folder) print one line
and exit 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from .. import plants
from ..model.checkpoint import load_model, shipped_checkpoint

__all__ = ["main", "COMMANDS", "PLANT_AT_THE_EDGE", "resolve_plant"]

#: command -> (module, one-line help)
COMMANDS = {
    "train": ("ctxctrl.apps.train_cli", "train a contextual controller through the curriculum (resumable)"),
    "evaluate": ("ctxctrl.apps.evaluate_cli", "paper protocol, noise-free comparison and robustness map"),
    "reproduce": ("ctxctrl.evaluation.reproduce", "regenerate the paper's Fig. 3 and Table 3"),
    "plants": ("ctxctrl.plants.listing", "list the plant classes: signals, units, ranges and defaults"),
    "export": ("ctxctrl.apps.export", "write a controller as a standalone ONNX step (runs with numpy + onnxruntime)"),
    "serve": (
        "ctxctrl.apps.serve.cli",
        "run a controller against an OPC UA server (asyncua), safely; --config loop.toml",
    ),
    "plant-server": ("ctxctrl.apps.plant_server", "an OPC UA server simulating one plant of a class, to try serve on"),
}


#: commands whose module takes a checkpoint but no class: the command line adds ``--plant`` and resolves it here
#: (:func:`resolve_plant`): the class (a user's file is imported) and the checkpoint checked to be of it
PLANT_AT_THE_EDGE = ("export",)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; only ``command``'s module is imported (all of them when None, e.g. for ``--help``)."""
    parser = argparse.ArgumentParser(prog="ctxctrl", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        if command in (None, name):
            importlib.import_module(module).configure_parser(p)
            if name in PLANT_AT_THE_EDGE and "--plant" not in p._option_string_actions:
                p.add_argument(
                    "--plant",
                    help="plant class of the checkpoint (`ctxctrl plants` lists them; a file my_plant.py also "
                    "works): without --checkpoint, that class's shipped controller; with it, checked to be one "
                    "of that class",
                )
    return parser


def resolve_plant(args) -> None:
    """Turn ``--plant`` of a :data:`PLANT_AT_THE_EDGE` command into its class once (a user's file imported,
    so the checkpoint's class is known below) and check ``--checkpoint`` against it: the shipped controller of
    the class where none is given, else a checkpoint of that class (the message of every path otherwise)."""
    if args.command not in PLANT_AT_THE_EDGE or getattr(args, "plant", None) is None:
        return

    cls = plants.get(args.plant)
    load_model(args.checkpoint, plant=cls)  # FileNotFoundError / ValueError saying what to pass
    if args.checkpoint is None:
        args.checkpoint = str(shipped_checkpoint(cls))


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = argv[0] if argv and argv[0] in COMMANDS else None
    args = build_parser(command).parse_args(argv)
    try:
        resolve_plant(args)
        return int(importlib.import_module(args._module).run(args) or 0)
    except (ValueError, OSError) as exc:
        print(f"ctxctrl {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"ctxctrl {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
