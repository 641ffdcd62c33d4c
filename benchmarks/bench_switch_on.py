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
"""
from __future__ import annotations

import argparse

from ctxctrl.evaluate import noise_free_comparison, paper_protocol
from ctxctrl.reports import markdown_table


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--section", choices=("noise-free", "paper"), default="noise-free")
    p.add_argument("--plants", type=int, default=None,
                   help="plants (default as ctxctrl evaluate: 100 noise-free, 20 for the paper protocol)")
    p.add_argument("--seed", type=int, default=0, help="ctxctrl evaluate's base seed (noise-free uses seed + 1)")
    p.add_argument("--controllers", default=None, help="comma-separated names (default: contextual, the "
                   "oracle and identified NMPC N_H = 10, with the EKF for the paper protocol, and the PID)")
    p.add_argument("--workers", type=int, default=2, help="NMPC worker processes")
    args = p.parse_args(argv)
    if args.section == "paper":
        names = args.controllers or "contextual,nmpc-oracle-10-ekf,nmpc-id-10-ekf,pid"
        res = paper_protocol(names.split(","), n_plants=args.plants or 20, seed=args.seed, workers=args.workers)
    else:
        names = args.controllers or "contextual,nmpc-oracle-10,nmpc-id-10,pid"
        res = noise_free_comparison(names.split(","), n_plants=args.plants or 100, seed=args.seed + 1,
                                    workers=args.workers)
    table = res.switch_on_frame()  # ctxctrl.reports.ComparisonResult.switch_on_frame
    windows = [c for c in table.columns if c.startswith("M-RMSE from")]
    oracle = table[table.controller.str.contains("oracle")]
    for c in windows:  # the ratio to the (first) oracle NMPC beside each figure
        ref = float(oracle[c].iloc[0]) if len(oracle) else None
        table[c] = [f"{v:.4f}" + (f" ({v / ref:.2f} x oracle)" if ref else "") for v in table[c]]
    print(markdown_table(table))

if __name__ == "__main__":
    main()
