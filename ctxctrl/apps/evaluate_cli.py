"""The ``ctxctrl evaluate`` command: its arguments, their checks before ``--out`` is touched, the sections run
(:mod:`ctxctrl.evaluation.evaluate`) and their text printed and swapped into the evaluation folder
(:mod:`ctxctrl.evaluation.folder`).

The edge: the class's name and the controllers' names are turned into objects here, once (the class by
:func:`ctxctrl.plants.get`, each controller name by :func:`ctxctrl.controllers.registry.parse`); the sections below
take those objects.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from .. import plants as _plants
from ..controllers import fixed_pid, registry
from ..controllers.contextual import check_device
from ..controllers.registry import contextual_status
from ..core.validation import MAX_SIZE, check_int, check_seed
from ..evaluation import experiments
from ..evaluation import folder as evaluation_folder
from ..evaluation.comparison import default_workers
from ..evaluation.evaluate import (
    NOISE_LEVELS,
    ROBUSTNESS_LEVELS,
    SECTIONS,
    check_levels,
    check_noise_levels,
    long_run_references,
)
from ..evaluation.results import ComparisonResult
from ..plants import MAX_PERTURBATION
from ..sim.disturbances import MAX_EPISODE_S, MIN_DISTURBANCE_LENGTH

__all__ = ["configure_parser", "run"]


def configure_parser(parser) -> None:
    """Arguments of ``ctxctrl evaluate``.

    Long because it is one ``add_argument`` call per flag, each with its help text, best read in the order
    ``--help`` shows them.
    """
    parser.add_argument(
        "--plant",
        default=None,
        help=f"plant class to evaluate (`ctxctrl plants` lists them; default {_plants.DEFAULT})",
    )
    parser.add_argument(
        "--out", default=None, help="output folder (JSON, CSV, HTML); default results/evaluate/<plant class>"
    )
    parser.add_argument(
        "--sections",
        default=None,
        help=f"comma-separated subset of {', '.join(SECTIONS)}; default every section that applies "
        "to the class (paper-sd: the paper protocol under the authors' noise reading, for a "
        "class with the authors' published figures)",
    )
    parser.add_argument(
        "--controllers",
        default=None,
        help="comma-separated names: " + registry.allowed_forms().replace("%", "%%") + " (NMPC "
        "suffixes: -ekf, an EKF on the measured output; -of, offset-free); default: each "
        "section's own set (ctxctrl.evaluation.evaluate.SECTION_CONTROLLERS)",
    )
    parser.add_argument("--seed", type=int, default=0, help="base seed; each section derives its own")
    parser.add_argument("--paper-plants", type=int, default=20, help="plants of the paper protocol")
    parser.add_argument("--noise-free-plants", type=int, default=100, help="plants of the noise-free comparison")
    parser.add_argument("--robustness-plants", type=int, default=50, help="plants per perturbation level")
    parser.add_argument(
        "--levels",
        default=None,
        help="perturbation levels of the robustness map [± %%, the widest constant's], comma-"
        "separated; default "
        + ",".join(f"{v * 100:g}" for v in ROBUSTNESS_LEVELS)
        + " scaled to the class's widest level over 5 %%",
    )
    parser.add_argument(
        "--length",
        type=int,
        default=100,
        help="episode length [samples] of paper, noise-free, robustness and noise-sweep",
    )
    parser.add_argument(
        "--noise-levels",
        default=",".join(f"{v:g}" for v in NOISE_LEVELS),
        help="noise sweep: multiples of the class's noise variances (`ctxctrl plants` shows them), comma-separated",
    )
    parser.add_argument("--noise-plants", type=int, default=20, help="plants of the noise sweep")
    parser.add_argument("--long-plants", type=int, default=50, help="plants of the long run")
    parser.add_argument("--long-length", type=int, default=3600, help="long run length [samples]")
    parser.add_argument("--long-step", type=int, default=120, help="long run: hold of each reference level [samples]")
    parser.add_argument("--long-block", type=int, default=600, help="long run: block of the M-RMSE table [samples]")
    parser.add_argument(
        "--drift-start",
        type=int,
        default=600,
        help="long run: first moment of the input drift [samples] (a multiple of --long-step)",
    )
    parser.add_argument("--disturbance-plants", type=int, default=5, help="plants of the disturbance section")
    parser.add_argument(
        "--disturbance-length",
        type=int,
        default=600,
        help=f"disturbance episode length [samples], >= {MIN_DISTURBANCE_LENGTH}",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help=f"NMPC worker processes (default min(2, cpu count) = {default_workers()})",
    )
    parser.add_argument("--contextual", default=None, help="checkpoint of the contextual controller")
    parser.add_argument("--device", default="cpu", help="where the contextual controller runs: cpu, cuda or cuda:N")
    parser.add_argument(
        "--state-estimate",
        default="true",
        choices=("true", "ekf"),
        help="NMPC initial state: the true plant state (paper) or an EKF on the measurement",
    )
    parser.add_argument(
        "--preview",
        action="store_true",
        help="NMPC sees the true future reference (default: reference held over the horizon)",
    )
    parser.add_argument("--no-html", action="store_true", help="skip the HTML figures")


def _split(text: str) -> list[str]:
    return [s.strip() for s in str(text).split(",") if s.strip()]


def _checked_sections(args, plant) -> list[str]:
    """``--sections`` (default every section that applies to ``plant``), once each; ValueError for a bad one."""
    sections = (
        [e.section for e in experiments.experiments() if e.applies(plant)]
        if args.sections is None
        else _split(args.sections)
    )
    bad = [s for s in sections if s not in SECTIONS]
    if bad or not sections:
        raise ValueError(f"--sections: unknown {bad or sections}; allowed: {', '.join(SECTIONS)}")
    sections = list(dict.fromkeys(sections))
    refused = [s for s in sections if not experiments.get(s).applies(plant)]
    if refused:
        raise ValueError(f"--sections: {refused} do not apply to the {plant.name}")
    return sections


def _checked_controllers(args, sections: list[str]):
    """``(controllers by section, all controllers once)`` from ``--controllers`` (default each section's own), each
    name parsed once, here at the edge, into its :class:`~ctxctrl.controllers.registry.ControllerSpec` (what the
    sections take); ValueError for a name of no registered kind."""
    chosen = None if args.controllers is None else list(dict.fromkeys(_split(args.controllers)))
    if chosen is not None and not chosen:
        raise ValueError(f"--controllers is empty; allowed: {registry.allowed_forms()}")
    names = {s: list(chosen or registry.section_controllers(s)) for s in sections}
    specs = {n: registry.parse(n) for n in dict.fromkeys(n for s in sections for n in names[s])}
    if args.contextual is not None and "contextual" not in specs:  # given, then silently unused
        raise ValueError(
            f"--contextual {args.contextual} is given but no chosen controller is the contextual one "
            f"(--controllers {','.join(specs)}): add contextual to --controllers or drop --contextual"
        )
    return {s: [specs[n] for n in names[s]] for s in sections}, list(specs.values())


def _checked_levels(args, sections: list[str]):
    """``(perturbation levels as fractions or None, noise multiples or None)`` from ``--levels``/``--noise-levels``."""
    if args.levels is not None and "robustness" not in sections:
        raise ValueError(
            f"--levels {args.levels} is given but --sections {','.join(sections)} has no robustness section, "
            "the one that uses it: add robustness to --sections or drop --levels"
        )
    try:
        levels = None if args.levels is None else [float(v) / 100 for v in _split(args.levels)]
    except ValueError:
        raise ValueError(f"--levels must be numbers in % separated by commas; got {args.levels!r}") from None
    if "robustness" in sections and levels is not None:
        try:
            check_levels(levels)
        except ValueError:
            raise ValueError(
                f"--levels must be distinct perturbation levels in [0, {MAX_PERTURBATION * 100:g}] %, "
                f"comma-separated; got {args.levels!r}"
            ) from None
    noise_levels = None
    if "noise-sweep" in sections:
        try:
            given = [float(v) for v in _split(args.noise_levels)]
        except ValueError:
            raise ValueError(
                f"--noise-levels must be numbers separated by commas (multiples of the class's noise variances, "
                f"1 = its test noise, e.g. 0,0.5,1,2); got {args.noise_levels!r}"
            ) from None
        try:
            noise_levels = check_noise_levels(given)
        except ValueError as exc:
            raise ValueError(f"--noise-levels {args.noise_levels!r}: {exc}") from None
    return levels, noise_levels


def _check_sizes(args, sections: list[str], plant) -> None:
    """ValueError for a bad plant count, seed, length, long-run or disturbance setting, worker count, or a
    section that would simulate more plant-samples per controller than ``MAX_SIZE`` allows."""
    arg = lambda name: (name, getattr(args, name.lstrip("-").replace("-", "_")))  # noqa: E731  ("--x-y" -> args.x_y)
    plants = {s: arg(experiments.get(s).plants_flag) for s in sections}
    for section in sections:
        check_int(*plants[section])
    check_seed("--seed", args.seed)
    check_int("--length [samples]", args.length)
    if "long-run" in sections:  # the same checks the experiment makes, before --out is touched
        check_int("--long-length [samples]", args.long_length, 1, MAX_EPISODE_S)
        check_int("--long-step [s]", args.long_step)
        check_int("--drift-start [s]", args.drift_start)
        try:
            long_run_references(
                1, length=args.long_length, step_s=args.long_step, drift_start_s=args.drift_start, plant=plant
            )
        except ValueError as exc:  # the library names length, step_s, drift_start_s: say which flags they are
            raise ValueError(
                f"--long-length {args.long_length} s, --long-step {args.long_step} s and --drift-start "
                f"{args.drift_start} s (length, step_s, drift_start_s) do not fit together: {exc}"
            ) from None
        block = check_int("--long-block [s]", args.long_block)
        if block > args.long_length:
            raise ValueError(f"--long-block ({block} s) must not exceed --long-length ({args.long_length} s)")
    if "disturbances" in sections:
        check_int("--disturbance-length [samples]", args.disturbance_length, MIN_DISTURBANCE_LENGTH, MAX_EPISODE_S)
    for section in sections:  # what one controller simulates, bounded before anything is allocated
        (flag, n), (length_flag, length) = plants[section], arg(experiments.get(section).length_flag)
        if n * length > MAX_SIZE["evaluate.plant_samples"]:
            raise ValueError(
                f"{flag} x {length_flag} = {n} x {length} = {n * length} plant-samples per controller; "
                f"at most {MAX_SIZE['evaluate.plant_samples']} (MAX_SIZE['evaluate.plant_samples']) "
                "are allowed: use fewer plants or shorter episodes"
            )
    if args.workers is not None:
        check_int("--workers", args.workers, 1, MAX_SIZE["workers"])


def _contextual_note(args, controllers: list, plant) -> str | None:
    """The contextual controller's note (None when it loads or is not chosen; ``controllers``: the parsed
    :class:`~ctxctrl.controllers.registry.ControllerSpec` objects); ValueError for a checkpoint given with
    ``--contextual`` or ``contextual@<path>`` that does not load."""
    for spec in controllers:  # "contextual@<path>": refused as --contextual is, before anything is written
        path = spec.checkpoint
        ctrl, note = (None, "") if path is None else contextual_status(path, args.device, plant=plant)
        if path is not None and ctrl is None:
            raise ValueError(f"--controllers {spec.name}: {note.split(': ', 1)[-1]}; nothing was written")
    names = [spec.name for spec in controllers]
    if "contextual" in names:
        ctrl, note = contextual_status(args.contextual, args.device, plant=plant)
        if ctrl is None and args.contextual is not None:
            raise ValueError(f"--contextual {args.contextual}: {note.split(': ', 1)[-1]}; nothing was written")
        if ctrl is None and names == ["contextual"]:
            raise ValueError(f"no controller to run: {note}")
        return note or None
    return None


def _check_args(args) -> dict:
    """Everything ``ctxctrl evaluate`` needs, checked before ``--out`` is touched: sections, controller
    names, numbers in range, the device, and that a contextual checkpoint given with ``--contextual``
    loads. Returns the parsed pieces; ValueError naming the argument otherwise."""

    plant = _plants.get(args.plant)
    if args.out is None:
        args.out = f"results/evaluate/{plant.name}"
    sections = _checked_sections(args, plant)
    per_section, controllers = _checked_controllers(args, sections)
    levels, noise_levels = _checked_levels(args, sections)
    _check_sizes(args, sections, plant)
    check_device(args.device)  # a bad --device is an error, not a skipped controller
    contextual = _contextual_note(args, controllers, plant)
    evaluation_folder.check_out(args.out, plant.name)  # a foreign, linked, shipped or other class's --out: refused
    return {
        "plant": plant,
        "sections": sections,
        "controllers": controllers,
        "per_section": per_section,
        "levels": levels,
        "noise_levels": noise_levels,
        "contextual_note": contextual,
    }


def _run_section(section: str, args, checked: dict, common: dict, progress, folder: Path):
    """Run one section (its registered runner) and save its files into ``folder``; returns ``(result, paths
    by kind)``."""
    experiment = experiments.get(section)
    res = experiment.run(checked["per_section"][section], args, checked, common, progress)
    return res, res.save(folder, experiment.prefix, html=not args.no_html)


def _section_text(res) -> str:
    text = res.markdown()
    best = experiments.best_non_oracle_line(res)
    if best:
        text += "\n\n" + best
    learning = res.in_context_text() if isinstance(res, ComparisonResult) else ""
    if learning:
        text += "\n\n" + learning
    anchor = _authors_anchor(res)
    if anchor:
        text += "\n\n" + anchor
    if getattr(res, "identification", None) is not None:
        s = res.identification.summary()
        u = res.unit
        paper = s.get(f"paper fresh RMSE [{u}]")
        text += (
            f"\n\nidentification ({s['plants']} plants): fresh-data RMSE {s[f'fresh RMSE pooled [{u}]']:.4g} {u}"
            + ("" if paper is None else f" (paper {paper})")
            + ", noise-free prediction RMSE "
            f"{s[f'fresh RMSE noise-free pooled [{u}]']:.4g} {u} (nominal model "
            f"{s[f'nominal model fresh RMSE noise-free pooled [{u}]']:.4g} {u})"
        )
    return text


def run(args) -> int:
    """``ctxctrl evaluate``: check every argument, run the chosen sections, swap the files into ``--out``.

    Nothing in ``--out`` changes until every section has run and every file is written (see
    :mod:`ctxctrl.evaluation.folder`); sections not chosen keep their files; a second concurrent run into the same
    ``--out`` is refused.
    """
    checked = _check_args(args)
    if checked["contextual_note"]:
        print(f"note: {checked['contextual_note']}")
    common = dict(
        plant=checked["plant"],
        workers=args.workers,
        contextual_path=args.contextual,
        contextual_device=args.device,
        length=args.length,
        nmpc_options={"state_estimate": args.state_estimate, **({"preview": True} if args.preview else {})},
    )

    def progress(fraction, message):
        if not os.environ.get("CTXCTRL_QUIET"):
            print(f"\r  [{fraction * 100:5.1f} %] {message[:90]:<90}", end="", file=sys.stderr, flush=True)

    printed = []
    with evaluation_folder.writing(args.out, checked["sections"], checked["plant"].name) as staged:
        staged.set_args({k: v for k, v in vars(args).items() if not k.startswith("_")})
        _plants.warn_if_changed(checked["plant"], staged.index.get("plant_fingerprint"), f"the results in {args.out}")
        staged.index["plant_fingerprint"] = _plants.fingerprint(checked["plant"])  # what the results were made with
        if any(spec.name == "pid-fixed" for spec in checked["controllers"]):
            # a class without committed gains: tuned into --out
            fixed_pid.provide_gains(checked["plant"], staged.path)
        for section in checked["sections"]:
            t0 = time.perf_counter()
            print(f"== {section} ==", flush=True)
            res, paths = _run_section(section, args, checked, common, progress, staged.path)
            if not os.environ.get("CTXCTRL_QUIET"):
                print(file=sys.stderr)
            text = _section_text(res)
            wall = time.perf_counter() - t0
            print(text, flush=True)
            staged.add_section(section, paths, text, wall)
            printed.append(f"({wall:.0f} s; files: {', '.join(str(staged.final_path(p)) for p in paths.values())})")
    print("\n".join(printed) + f"\nwritten: {args.out}", flush=True)
    return 0


def _authors_anchor(res) -> str:
    """The authors' published figures beside this run's, for a paper protocol under their noise reading."""
    pub = getattr(res, "plant", None) and res.plant.published
    if (
        not isinstance(res, ComparisonResult)
        or res.settings.get("noise reading") != "sd"
        or "authors contextual mean RMSE" not in (pub or {})
    ):
        return ""
    summary = res.summary_frame().set_index("controller") if res.trajectories else None
    u = res.unit
    rows = [("contextual", "contextual"), ("oracle NMPC", "NMPC oracle N=5"), ("identified NMPC", "NMPC id N=5")]
    ours = []
    for key, name in rows:
        ok = summary is not None and name in summary.index
        ours.append(
            f"{summary.loc[name, f'M-RMSE mean [{u}]']:.4g} ({summary.loc[name, f'M-RMSE std [{u}]']:.4g})"
            if ok
            else "–"
        )
    theirs = [f"{pub[f'authors {k} mean RMSE']:.4g} ({pub[f'authors {k} std RMSE']:.4g})" for k, _ in rows]
    return (
        "anchor: the authors' notebook (20 plants, noise standard deviation 0.1 = variance 0.01, their NMPCs "
        "Adam over 5 samples without input bounds, forward Euler; quoted, not re-run), mean (std) RMSE to y_d "
        f"[{u}]\n\n| | contextual | oracle NMPC (N=5) | identified NMPC (N=5) |\n|---|---|---|---|\n"
        f"| authors (published) | {' | '.join(theirs)} |\n| this run, same noise reading | {' | '.join(ours)} |"
    )
