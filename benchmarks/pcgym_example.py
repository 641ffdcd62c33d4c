"""ctxctrl's CSTR controllers on PC-Gym's own CSTR environment, scored by PC-Gym's ``policy_eval`` and metrics.

    pip install -e ".[pcgym]"
    python benchmarks/pcgym_example.py            # writes results/pcgym/

Four policies (:func:`ctxctrl.apps.gym.pcgym_policy`): the shipped contextual controller of the CSTR class, the
class's fixed PID (``checkpoints/cstr/fixed_pid.json``) and two oracle NMPCs (the true constants and the state
PC-Gym observes): ctxctrl's own, which tracks the class's reference model ``y_d = M r`` as the other two are
trained and tuned to, and one with the objective of PC-Gym's oracle (the squared set-point error, the future
set-points known). PC-Gym's environment is its ``make_env`` with its ``cstr`` model; ``reps`` rollouts per
policy, rollout ``i`` of every policy on member ``i`` of the class (drawn with the class's perturbation levels,
seeded), each a PC-Gym ``cstr`` model with that member's constants. PC-Gym's own oracle
(``policy_eval(..., oracle=True)``) is tried first; with numpy 2 it fails inside pcgym 0.1.8 (docs/gym.md) and
the NMPCs stand in for it.

PC-Gym's casadi integration builds a CVODES integrator at every step; this script builds it once per member
(``discretise_model``, the same integrator) and PC-Gym's environment steps with it
(``tests/test_gym_pcgym.py`` checks that the states are the same).

Printed and written (``--out``): PC-Gym's ``reproducibility_metric`` of the reward (mean over rollouts and
median absolute deviation, per sample, summed over the episode) and, from the same rollouts, the set-point
RMSE and ctxctrl's matching RMSE (to ``y_d = M r`` of the class's reference model) per policy; PC-Gym's own
figure of the rollouts (``plot_data``). A measurement, not a test.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

import torch

import ctxctrl
from ctxctrl import ReferenceModel
from ctxctrl.controllers.fixed_pid import fixed_pid
from ctxctrl.apps.gym import pcgym_policy

CLASS = ctxctrl.get_plant("cstr")
#: PC-Gym's quick-start episode (100 samples over 25 min, Ca's set-point in steps), its levels inside the class's
#: set-point range; the plant starts at rest at the class's x0 (Ca 0.88 mol/L)
SETPOINTS = (0.86, 0.89, 0.87, 0.90)
N_SAMPLES, T_SIM_MIN = 100, 25.0
O_SPACE = {"low": np.array([0.7, 300.0, 0.8]), "high": np.array([1.0, 350.0, 0.9])}  # PC-Gym's quick start's
MEMBER_SEED = 36  #: seed of the members the rollouts run on (issue 36)


def env_params(setpoints=SETPOINTS, noise_percentage: float = 0.0) -> dict:
    """PC-Gym's ``env_params`` of the episode: its ``cstr`` model, normalised observations and actions."""
    hold = N_SAMPLES // len(setpoints)
    sp = [level for level in setpoints for _ in range(hold)]
    sp += [setpoints[-1]] * (N_SAMPLES - len(sp))
    x0 = CLASS.x0
    params = {
        "N": N_SAMPLES,
        "tsim": T_SIM_MIN,
        "SP": {"Ca": sp},
        "o_space": O_SPACE,
        "a_space": {"low": CLASS.input_low.copy(), "high": CLASS.input_high.copy()},
        "x0": np.array([x0[0], x0[1], sp[0]]),
        "model": "cstr",
        "normalise_a": True,
        "normalise_o": True,
        "integration_method": "casadi",
    }
    if noise_percentage:
        params.update(noise=True, noise_percentage=noise_percentage)
    return params


def pcgym_model(theta):
    """PC-Gym's ``cstr`` model with a member's constants (ctxctrl's CSTR names its constants as PC-Gym does)."""
    from pcgym.model_classes import cstr

    return cstr(**dict(zip(CLASS.constant_names, map(float, theta))), int_method="casadi")


def member_env_class(members):
    """A PC-Gym ``make_env`` whose reset ``i`` runs member ``i % len(members)`` (a PC-Gym ``cstr`` with its
    constants), integrated by one CVODES integrator per member instead of one per step."""
    from pcgym import make_env

    class MemberEnv(make_env):
        resets = 0  # of every instance: policy_eval makes one environment, PC-Gym's oracle another
        integrators: dict = {}

        def reset(self, seed: int = 0, **kwargs):
            i = MemberEnv.resets % len(members)
            MemberEnv.resets += 1
            self.member = i
            self.env_params["custom_model"] = pcgym_model(members.theta[i])
            self.model = self.env_params["custom_model"]
            out = super().reset(seed=seed, **kwargs)
            if i not in MemberEnv.integrators:
                MemberEnv.integrators[i] = self.int_eng.discretise_model(self.int_eng.casadi_model_func, self.dt)
            step = MemberEnv.integrators[i]
            nx = self.Nx_oracle
            self.int_eng.casadi_step = lambda state, uk: step(x0=state[:nx], p=uk)
            return out

    return MemberEnv


def policies(members, env_class, horizon: int) -> dict:
    """ctxctrl's controllers as PC-Gym policies; the oracles read the member of the current rollout.

    Two oracle NMPCs: ctxctrl's own (tracks ``y_d = M r``, the class's task) and one with PC-Gym's oracle's
    objective (the squared set-point error, the future set-points known; no reference model).
    """
    params = env_class.current_params
    current = lambda: members[(env_class.resets - 1) % len(members)]  # the member the last reset started
    setpoint = ReferenceModel(0.0, 0.0, 0.0, 1.0)  # y_d = r
    sp = np.asarray(params["SP"]["Ca"], dtype=float)
    return {
        "contextual": pcgym_policy(ctxctrl.load_controller(plant=CLASS), params, name="contextual"),
        "PID fixed": pcgym_policy(fixed_pid(CLASS), params, name="PID fixed"),
        f"NMPC oracle N={horizon}": pcgym_policy(ctxctrl.NMPC(horizon, plant=CLASS), params, plants=current),
        f"NMPC oracle N={horizon}, set-point": pcgym_policy(
            ctxctrl.NMPC(horizon, plant=CLASS, reference_model=setpoint, preview=sp), params, plants=current
        ),
    }


def try_pcgym_oracle(env_class, params, horizon: int) -> str:
    """Run PC-Gym's own oracle for one rollout; returns "" or why it failed."""
    from pcgym.policy_evaluation import policy_eval

    try:
        evaluator = policy_eval(env_class, {}, 1, params, oracle=True, MPC_params={"N": horizon, "R": np.zeros((1, 1))})
        evaluator.get_rollouts()
    except Exception as exc:  # pcgym 0.1.8 with numpy 2: a TypeError in its p_fun
        return f"{type(exc).__name__}: {exc}"
    return ""


def scores(data: dict, params: dict) -> list[dict]:
    """Per policy: PC-Gym's reproducibility metric of the return over the rollouts, and the set-point and
    matching RMSE."""
    from pcgym import reproducibility_metric

    # on the returns (1, reps): PC-Gym's MAD broadcasts only over one axis (per-sample rewards (1, N, reps) fail)
    returns = {name: {"r": d["r"].sum(axis=1)} for name, d in data.items()}
    metric = reproducibility_metric(dispersion="mad", performance="mean", scalarised_weight=-2.0)
    performance = metric.policy_performance_metric(returns, "r")
    dispersion = metric.policy_dispersion_metric(returns, "r")
    scalarised = metric.scalarised_performance(returns, "r")
    sp = np.asarray(params["SP"]["Ca"])
    rows = []
    for name, d in data.items():
        ca, r_seen = d["x"][0].T, d["x"][CLASS.n_states].T  # (reps, N): the output, the set-point it was shown
        y_d = CLASS.reference_model.simulate(r_seen, ca[:, 0])
        rows.append(
            {
                "policy": name,
                "PC-Gym return, mean": float(performance[name]["r"][0]),
                "PC-Gym return, MAD": float(dispersion[name]["r"][0]),
                "PC-Gym scalarised (mean - 2 MAD)": float(scalarised[name]["r"][0]),
                "return, worst rollout": float(returns[name]["r"].min()),
                "set-point RMSE [mol/L]": float(np.sqrt(np.mean((ca[:, 1:] - sp[None, 1:]) ** 2))),
                "M-RMSE [mol/L]": float(np.mean(np.sqrt(np.mean((y_d - ca) ** 2, axis=1)))),
                "Tc range [K]": f"{d['u'][0].min():.2f}-{d['u'][0].max():.2f}",
            }
        )
    return rows


def run(reps: int = 8, horizon: int = 10, noise_percentage: float = 0.0, out: Path | None = None, seed: int = 0):
    """Run the comparison; returns ``(rows, info)`` and writes ``metrics.csv``, ``run.json`` and the figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pcgym
    from pcgym.policy_evaluation import policy_eval

    torch.set_num_threads(1)  # one token per step: more threads only contend (2 cores here)
    warnings.filterwarnings("ignore", category=UserWarning, module="gymnasium")  # PC-Gym's float64 spaces
    warnings.filterwarnings("ignore", category=FutureWarning, module="casadi")  # PC-Gym's np.exp on symbols
    np.random.seed(seed)  # PC-Gym's measurement noise draws from numpy's global generator
    members = CLASS.sample_plants(reps, seed=MEMBER_SEED)
    params = env_params(noise_percentage=noise_percentage)
    env_class = member_env_class(members)
    env_class.current_params = params
    t0 = time.perf_counter()
    oracle_error = try_pcgym_oracle(env_class, params, horizon)
    env_class.resets = 0
    pols = policies(members, env_class, horizon)
    t1 = time.perf_counter()
    evaluator = policy_eval(env_class, pols, reps, params)
    data = evaluator.get_rollouts()
    seconds = time.perf_counter() - t1
    rows = scores(data, params)
    info = {
        "pcgym": getattr(pcgym, "__version__", _version("pcgym")),
        "numpy": np.__version__,
        "reps (members of the class)": reps,
        "member seed": MEMBER_SEED,
        "set-points [mol/L]": list(SETPOINTS),
        "samples": N_SAMPLES,
        "tsim [min]": T_SIM_MIN,
        "PC-Gym noise_percentage": noise_percentage,
        "NMPC horizon": horizon,
        "PC-Gym oracle": "ran" if not oracle_error else f"failed: {oracle_error}",
        "oracle attempt [s]": round(t1 - t0, 1),
        "policy_eval [s]": round(seconds, 1),
    }
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        with open(out / "metrics.csv", "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        (out / "run.json").write_text(json.dumps(info, indent=1) + "\n")
        evaluator.plot_data(data)  # PC-Gym's own figure (median and range over the rollouts, the set-point)
        fig = plt.gcf()
        fig.suptitle(f"ctxctrl's CSTR controllers on PC-Gym's CSTR: {reps} members of the class", y=1.0)
        fig.savefig(out / "rollouts.png", dpi=80, bbox_inches="tight")
        plt.close("all")
    return rows, info


def _version(package: str) -> str:
    from importlib.metadata import version

    return version(package)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--reps", type=int, default=8, help="rollouts per policy, one member of the class each")
    p.add_argument("--horizon", type=int, default=10, help="the oracle NMPC's horizon [samples]")
    p.add_argument(
        "--noise", type=float, default=0.0, help="PC-Gym's noise_percentage (relative sd on every observed state)"
    )
    p.add_argument("--out", type=Path, default=Path("results/pcgym"), help="folder of metrics.csv, run.json, figure")
    args = p.parse_args(argv)
    rows, info = run(args.reps, args.horizon, args.noise, args.out)
    for key, value in info.items():
        print(f"{key}: {value}")
    width = max(len(k) for k in rows[0])
    for row in rows:
        print()
        for key, value in row.items():
            print(f"  {key:<{width}}  {value:.6g}" if isinstance(value, float) else f"  {key:<{width}}  {value}")
    print(f"\nwritten: {args.out}/metrics.csv, run.json, rollouts.png", file=sys.stderr)


if __name__ == "__main__":
    main()
