"""``ctxctrl plants``: the registered plant classes with their signals, constants and defaults."""

from __future__ import annotations

from . import get, names

__all__ = ["describe", "configure_parser", "run"]


def describe(plant, constants: bool = False) -> str:
    """A plain-text description of a plant class: signals (units, ranges), sample time, task defaults,
    disturbances and, with ``constants``, the constants table."""
    c = get(plant)
    sig = lambda s, brackets: f"{s.name} [{s.unit}] {brackets[0]}{s.low:g}, {s.high:g}{brackets[1]} ({s.label})"  # noqa: E731
    lines = [
        f"{c.name}: {c.title}",
        "  states:  " + "; ".join(sig(s, "(]") for s in c.states),
        "  inputs:  " + "; ".join(sig(s, "[]") for s in c.inputs),
        f"  output:  {c.output.name} [{c.output.unit}]",
        f"  sample time {c.ts:g} s; start x0 = {', '.join(f'{v:.6g}' for v in c.x0)} held by u0 = "
        f"{', '.join(f'{v:.6g}' for v in c.u0)}",
        f"  set-points {c.setpoint_range[0]:g}-{c.setpoint_range[1]:g} {c.output.unit}, held "
        f"{c.hold_range[0]}-{c.hold_range[1]} samples; reference model x+ = {c.reference_model.a:.4f} x + "
        f"{c.reference_model.b:.4f} r, y_d = {c.reference_model.c:.4f} x + {c.reference_model.d:.4f} r",
        f"  perturbation: ±{c.perturbation * 100:g} % by default"
        + (
            ""
            if len(set(c.perturbation_levels)) == 1
            else " (per constant: "
            + ", ".join(f"{k.name} ±{v * 100:g} %" for k, v in zip(c.constants, c.perturbation_levels))
            + ")"
        )
        + ("; inadmissible members redrawn" if c.admissible is not None else ""),
        f"  test noise: process variance {c.noise.process_var}, measurement variance {c.noise.measurement_var}",
        "  disturbances: " + (", ".join(f"{k} ±{v * 100:g} %" for k, v in c.disturbance_sizes.items()) or "none"),
    ]
    if c.notes:
        lines.append(f"  notes: {c.notes}")
    if constants:
        lines.append("  constants:")
        lines.extend(f"    {k.name:>10} = {k.nominal:<12.6g} {k.unit:<16} {k.meaning}" for k in c.constants)
    return "\n".join(lines)


def configure_parser(p) -> None:
    p.add_argument("names", nargs="*", help="classes to describe (default all; a file my_plant.py also works)")
    p.add_argument(
        "--plant",
        action="append",
        default=[],
        help="a class to describe, as every other command takes it (a name or a file my_plant.py; repeatable)",
    )
    p.add_argument("--constants", action="store_true", help="also list each class's constants table")


def run(args) -> int:
    chosen = list(dict.fromkeys([*args.names, *args.plant]))
    for i, name in enumerate(chosen or names()):
        print(("\n" if i else "") + describe(name, constants=args.constants))
    return 0
