"""Where the noise-free gap to the oracle NMPC lies: the first samples after switch-on, or the tracking.

Every episode starts from the paper's initial condition (the nominal plant's steady state) on a plant whose
constants differ by up to ±5 %, so each plant drifts from sample 0 on in its own direction. The oracle
NMPC knows the constants and holds the plant from the first input; any controller that does not know them
(the contextual controller, the PID) chooses its first input before the plant has shown anything, and
meets the drift one sample later. The identified NMPC knows the constants identified from an open-loop
experiment beforehand.

Runs ``ctxctrl evaluate``'s noise-free section, or with ``--section paper`` its paper protocol (the
paper's noise; same plants, references and seeds), and prints per controller the median M-RMSE [%] (of
the true output) over the whole episode, from 5 s and from 10 s on, the median |y - y_d| at sample 1 [%],
and the share of the squared error in the first 5 samples.

With ``--handover`` (noise-free only) it also prices the information the oracle has at sample 0: the
oracle NMPC N_H = 10 taking over after the first 1, 2 or 5 inputs came from a controller that does not
know the plant (the nominal-model NMPC N_H = 10 with the true state, the best plant-agnostic model-based
input at hand, or the contextual controller), on the same episodes, in the same table. The 1-s rows are
what a controller that knew every constant exactly after its first input would score.
"""

from __future__ import annotations

import argparse

from ctxctrl import Handover, closed_loop, load_controller, nominal_plant
from ctxctrl.controllers.nmpc import NMPC, oracle_nmpc
from ctxctrl.evaluation.evaluate import ComparisonResult, noise_free_comparison, paper_protocol
from ctxctrl.evaluation.results import markdown_table

HANDOVER_AT = (1, 2, 5)  #: samples the plant-agnostic controller runs before the oracle takes over


def handover_result(result, contextual_path=None, at=HANDOVER_AT) -> ComparisonResult:
    """The oracle NMPC N_H = 10 taking over after ``at`` samples of a controller that does not know the
    constants, on ``result``'s plants and references (noise-free, the paper's initial condition)."""
    reference = next(iter(result.trajectories.values())).r
    oracle = oracle_nmpc(10)
    firsts = (NMPC(10, constants=nominal_plant(), name="NMPC nominal N=10"), load_controller(contextual_path))
    runs = [closed_loop(Handover(first, oracle, at=k), result.plants, reference) for first in firsts for k in at]
    return ComparisonResult("handover to the oracle", {t.name: t for t in runs}, result.plants)


def with_oracle_ratios(table, oracle_row):
    """``table`` (a switch-on frame) with each M-RMSE column's ratio to ``oracle_row``'s beside its figures."""
    for c in (c for c in table.columns if c.startswith("M-RMSE from")):
        ref = float(oracle_row[c]) if oracle_row is not None else None
        table[c] = [f"{v:.4f}" + (f" ({v / ref:.3f} x oracle)" if ref else "") for v in table[c]]
    return table


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--section", choices=("noise-free", "paper"), default="noise-free")
    p.add_argument(
        "--plants",
        type=int,
        default=None,
        help="plants (default as ctxctrl evaluate: 100 noise-free, 20 for the paper protocol)",
    )
    p.add_argument("--seed", type=int, default=0, help="ctxctrl evaluate's base seed (noise-free uses seed + 1)")
    p.add_argument(
        "--controllers",
        default=None,
        help="comma-separated names (default: contextual, the "
        "oracle and identified NMPC N_H = 10, with the EKF for the paper protocol, and the PID)",
    )
    p.add_argument("--workers", type=int, default=2, help="NMPC worker processes")
    p.add_argument("--contextual", default=None, help="contextual checkpoint (default: the shipped one)")
    p.add_argument(
        "--handover",
        action="store_true",
        help="also the oracle NMPC taking over after 1, 2, 5 plant-agnostic inputs (noise-free only)",
    )
    args = p.parse_args(argv)
    if args.handover and args.section != "noise-free":
        p.error("--handover runs on the noise-free section only")
    if args.section == "paper":
        names = args.controllers or "contextual,nmpc-oracle-10-ekf,nmpc-id-10-ekf,pid"
        res = paper_protocol(
            names.split(","),
            n_plants=args.plants or 20,
            seed=args.seed,
            workers=args.workers,
            contextual_path=args.contextual,
        )
    else:
        names = args.controllers or "contextual,nmpc-oracle-10,nmpc-id-10,pid"
        res = noise_free_comparison(
            names.split(","),
            n_plants=args.plants or 100,
            seed=args.seed + 1,
            workers=args.workers,
            contextual_path=args.contextual,
        )
    table = res.switch_on_frame()  # ctxctrl.evaluation.results.ComparisonResult.switch_on_frame
    oracles = table[table.controller.str.contains("oracle")]
    oracle_row = oracles.iloc[0] if len(oracles) else None  # the ratios are to the (first) oracle NMPC
    print(markdown_table(with_oracle_ratios(table.copy(), oracle_row)))
    if args.handover:
        print("\nThe oracle NMPC N_H = 10 taking over after plant-agnostic inputs (same episodes):")
        handover = handover_result(res, args.contextual).switch_on_frame()
        print(markdown_table(with_oracle_ratios(handover, oracle_row)))


if __name__ == "__main__":
    main()
