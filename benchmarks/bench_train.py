"""Training and inference speed of the contextual controller, measured in one run.

Prints: closed-loop training episodes per second (forward + backward + optimiser step through 100-sample
closed loops, KV-cached), the speed ratio of the KV-cached rollout over re-running the whole prefix at
every sample (the authors' approach), and inference time per control step at batch 1.
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from ctxctrl.controllers.contextual import ContextualController
from ctxctrl.model import ContextualControllerModel, ControllerConfig
from ctxctrl.plant import torch_step
from ctxctrl.train import ClosedLoopRollout, TrainConfig, draw_episodes


def recompute_rollout(model, theta, r, x0, u_init):
    """Closed loop that re-runs the Transformer over the whole prefix at every sample (no cache)."""
    x, e_hist, u_hist, ys = x0, [], [u_init], []
    low, high = torch.zeros(2), torch.full((2,), 400.0)
    for k in range(r.shape[1]):
        y = x[:, 0]
        ys.append(y)
        e_hist.append(r[:, k] - y)
        u = model(torch.stack(e_hist, 1), torch.stack(u_hist, 1), u_init)[:, -1]
        u = torch.clamp(u, low, high)
        u_hist.append(u)
        x = torch_step(x, u, theta)
    return torch.stack(ys, 1)


def time_training(config: ControllerConfig, batch: int, iters: int) -> float:
    torch.manual_seed(0)
    model = ContextualControllerModel(config)
    rollout = ClosedLoopRollout(model)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    cfg = TrainConfig(model=config, batch_size=batch)
    times = []
    for i in range(iters):
        t0 = time.perf_counter()
        ep = draw_episodes(cfg, 3, batch, [0, 3, i])
        loss = torch.mean((rollout(ep.theta, ep.r, ep.x0, ep.u_init)[0] - ep.y_d) ** 2)
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    return batch / statistics.median(times)


def time_rollouts(config: ControllerConfig, batch: int) -> tuple[float, float]:
    torch.manual_seed(0)
    model = ContextualControllerModel(config)
    ep = draw_episodes(TrainConfig(model=config), 3, batch, [0, 3, 0])
    out = []
    for fn in (lambda: ClosedLoopRollout(model)(ep.theta, ep.r, ep.x0, ep.u_init)[0],
               lambda: recompute_rollout(model, ep.theta, ep.r, ep.x0, ep.u_init)):
        t0 = time.perf_counter()
        fn().square().mean().backward()
        out.append(time.perf_counter() - t0)
    return out[0], out[1]


def time_inference(config: ControllerConfig, steps: int = 100, repeats: int = 5) -> float:
    torch.manual_seed(0)
    ctrl = ContextualController(ContextualControllerModel(config))
    per_step = []
    for _ in range(repeats):
        ctrl.reset(1)
        for k in range(steps):
            t0 = time.perf_counter()
            ctrl.step(np.array([25.0]), np.array([24.9]))
            per_step.append(time.perf_counter() - t0)
    return statistics.median(per_step) * 1e3


def time_fast_paths(config: ControllerConfig, steps: int = 200) -> dict:
    """Per-step time at batch 1 [ms] of the fixed-shape step compiled by inductor (with its compile time [s])
    and of the ONNX export run by onnxruntime, against eager in the same run."""
    import tempfile

    import onnxruntime as ort

    from ctxctrl.controllers.contextual import save_model
    from ctxctrl.export import export_onnx, initial_onnx_state

    torch.manual_seed(0)
    model = ContextualControllerModel(config).eval()
    u0 = torch.tensor([list(config.u_nominal)])
    core = torch.compile(model.step_advanced, fullgraph=True, dynamic=False)

    def run(fixed, step):
        state, u, ts = model.start(u0, fixed_shape=fixed), u0, []
        with torch.inference_mode():
            for _ in range(steps):
                t0 = time.perf_counter()
                u = step(torch.tensor([0.1]), u, state)
                ts.append(time.perf_counter() - t0)
        return statistics.median(ts) * 1e3

    def compiled(e, u, state):
        state["cache"].advance()
        return core(e, u, state)

    out = {"eager": run(False, model.step)}
    t0 = time.perf_counter()
    with torch.inference_mode():
        state = model.start(u0, fixed_shape=True)
        compiled(torch.tensor([0.1]), u0, state)
        compiled(torch.tensor([0.1]), u0, state)
    out["compile_s"] = time.perf_counter() - t0
    out["inductor"] = run(True, compiled)
    with tempfile.TemporaryDirectory() as tmp:
        save_model(model, f"{tmp}/c.pt")
        export_onnx(f"{tmp}/c.pt", f"{tmp}/c.onnx")
        so = ort.SessionOptions()
        so.intra_op_num_threads = so.inter_op_num_threads = 1
        session = ort.InferenceSession(f"{tmp}/c.onnx", so)
        shape = [config.n_layer, 1, config.n_head, config.n_ctx, config.n_embd // config.n_head]
        inputs = initial_onnx_state({"buffer_shape": shape}, config.u_nominal)
        inputs["e"] = np.array([0.1], np.float32)
        ts = []
        for k in range(steps):
            t0 = time.perf_counter()
            u, keys, values, s, p = session.run(None, inputs)
            ts.append(time.perf_counter() - t0)
            inputs.update(u_prev=u, keys=keys, values=values, pid_sum=s, pid_prev=p, t=np.array(k + 1, np.int64))
        out["onnxruntime"] = statistics.median(ts) * 1e3
    return out


def time_trivial_op(n: int = 2000) -> float:
    """Median wall time of one trivial torch op on a (1, 32) tensor [us]: the per-op overhead floor."""
    x, ts = torch.zeros(1, 32), []
    with torch.inference_mode():
        for _ in range(n):
            t0 = time.perf_counter()
            x.add(1.0)
            ts.append(time.perf_counter() - t0)
    return statistics.median(ts) * 1e6


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=128, help="episodes per training iteration")
    p.add_argument("--iters", type=int, default=3, help="timed training iterations per configuration")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    shipped = ControllerConfig(n_layer=4)
    paper = ControllerConfig()
    print(f"one trivial torch op: {time_trivial_op():.1f} us (per-op overhead floor of this machine)")
    for batch in sorted({32, args.batch}):
        eps = time_training(shipped, batch, args.iters)
        print(f"training, shipped (4 layers), batch {batch}: {eps:.1f} closed-loop episodes/s "
              f"(target >= 200/s; the paper: about 0.1/s)")
    eps = time_training(paper, args.batch, args.iters)
    print(f"training, paper (8 layers), batch {args.batch}: {eps:.1f} closed-loop episodes/s")
    for batch in (1, 32, args.batch):
        cached, full = time_rollouts(paper, batch)
        print(f"rollout + backward, paper model, batch {batch}, 100 samples: KV cache {cached:.2f} s, "
              f"full-prefix recompute {full:.2f} s -> {full / cached:.1f}x (target >= 10x)")
    for label, cfg in (("shipped (4 layers)", shipped), ("paper (8 layers)", paper)):
        print(f"inference per control step, batch 1, {label}: {time_inference(cfg):.3f} ms "
              f"(target <= 0.1 ms; the paper: 2.8 ms)")
    fast = time_fast_paths(shipped)
    print(f"fast paths, shipped (4 layers), batch 1, same run: eager {fast['eager']:.3f} ms, inductor-compiled "
          f"fixed-shape step {fast['inductor']:.3f} ms ({fast['eager'] / fast['inductor']:.1f}x; compile "
          f"{fast['compile_s']:.0f} s), ONNX Runtime {fast['onnxruntime']:.3f} ms "
          f"({fast['eager'] / fast['onnxruntime']:.1f}x)")


if __name__ == "__main__":
    main()
