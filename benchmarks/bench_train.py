"""Training and inference speed of the contextual controller, measured in one run.

Prints: closed-loop training episodes per second (forward + backward + optimiser step through 100-sample
closed loops, KV-cached; eager and with ``compile=True``), the speed ratio of the KV-cached rollout over
re-running the whole prefix at every sample (the authors' approach), and the controller's step against the
oracle NMPC's at batch 1 (eager, compiled, the ONNX export), the compiled step against the eager one at
larger batches (where ``compile=True`` stops paying), and per plant at 1000 plants in one batch.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path
from unittest import mock

import numpy as np
import torch

from ctxctrl.model.compiled import CACHE_ENV, CompiledStep
from ctxctrl.controllers.contextual import ContextualController
from ctxctrl.controllers.nmpc import oracle_nmpc
from ctxctrl.model.kv_cache import EAGER_KERNELS, KVCache, compiled_kernels
from ctxctrl.model.transformer import ContextualControllerModel, ControllerConfig
from ctxctrl.plants import nominal_plant
from ctxctrl.plants.evaporator import EVAPORATOR
from ctxctrl.sim.references import step_reference
from ctxctrl.sim.simulate import closed_loop, loop_step
from ctxctrl.training.config import TrainConfig
from ctxctrl.training.rollout import ClosedLoopRollout, draw_episodes


def recompute_rollout(model, theta, r, x0, u_init):
    """Closed loop that re-runs the Transformer over the whole prefix at every sample (no cache)."""
    x, e_hist, u_hist, ys = x0, [], [u_init], []
    for k in range(r.shape[1]):
        y = x[:, EVAPORATOR.output_index]
        ys.append(y)
        e_hist.append(r[:, k] - y)
        u, x, _ = loop_step(EVAPORATOR, x, model(torch.stack(e_hist, 1), torch.stack(u_hist, 1), u_init)[:, -1], theta)
        u_hist.append(u)
    return torch.stack(ys, 1)


def time_training(
    config: ControllerConfig, batch: int, iters: int, compile: bool = False, length: int = 100, stage: int = 3
) -> float:
    """Closed-loop training episodes/s (rollout, backward, AdamW step) of ``length``-sample episodes of
    curriculum ``stage``, median over ``iters`` iterations."""
    torch.manual_seed(0)
    model = ContextualControllerModel(config)
    rollout = ClosedLoopRollout(model, compile=compile)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    cfg = TrainConfig(config.plant, model=config, batch_size=batch, episode_length=length)
    times = []
    for i in range(iters + compile):  # with compile, the first iteration compiles: not timed
        t0 = time.perf_counter()
        ep = draw_episodes(cfg, stage, batch, [0, stage, i])
        loss = torch.mean((rollout(ep.theta, ep.r, ep.x0, ep.u_init)[0] - ep.y_d) ** 2)
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    return batch / statistics.median(times[compile:])


def reading_every_written_slot():
    """A patch of :meth:`KVCache.advance` that makes the eager attention read every slot written so far
    (invisible ones masked by the bias), not just the window of the last ``n_ctx`` samples: the baseline of
    the windowed read in episodes longer than the context."""
    advance = KVCache.advance

    def every_written_slot(cache, t=None):
        advance(cache, t)
        start = cache.window.start
        if start:
            masked = cache.bias.new_full((cache.bias.shape[0], start), float("-inf"))
            cache.bias, cache.window = torch.cat((masked, cache.bias), 1), slice(0, cache.window.stop)

    return mock.patch.object(KVCache, "advance", every_written_slot)


def time_rollouts(config: ControllerConfig, batch: int) -> tuple[float, float]:
    torch.manual_seed(0)
    model = ContextualControllerModel(config)
    ep = draw_episodes(TrainConfig(config.plant, model=config), 3, batch, [0, 3, 0])
    out = []
    for fn in (
        lambda: ClosedLoopRollout(model)(ep.theta, ep.r, ep.x0, ep.u_init)[0],
        lambda: recompute_rollout(model, ep.theta, ep.r, ep.x0, ep.u_init),
    ):
        t0 = time.perf_counter()
        fn().square().mean().backward()
        out.append(time.perf_counter() - t0)
    return out[0], out[1]


def time_inference(
    config: ControllerConfig, batch: int = 1, compile: bool = False, steps: int = 100, repeats: int = 3
) -> tuple[float, float]:
    """``ContextualController.step`` at ``batch`` episodes: (median ms per step, s until the first two steps
    are done, i.e. the compile time with ``compile``; the package cache is the caller's)."""
    torch.manual_seed(0)
    ctrl = ContextualController(ContextualControllerModel(config), compile=compile)
    r, y, per_step = np.full(batch, 25.0), np.full(batch, 24.9), []
    t0 = time.perf_counter()
    ctrl.reset(batch)
    ctrl.step(r, y)
    ctrl.step(r, y)
    first = time.perf_counter() - t0
    if compile and ctrl._compiled is None:
        raise RuntimeError("the compiled step fell back to eager: nothing compiled to time")
    for _ in range(repeats):
        ctrl.reset(batch)
        for k in range(steps):
            t0 = time.perf_counter()
            ctrl.step(r, y)
            per_step.append(time.perf_counter() - t0)
    return statistics.median(per_step) * 1e3, first


def time_batches(config: ControllerConfig, batches, steps: int = 20) -> dict:
    """``{batch: (compiled, eager, fused)}``, median ms per step of :class:`CompiledStep`, of the eager
    ``model.step`` and of the eager step with the fused attention kernels (what ``compile=True`` runs past
    ``COMPILED_MAX_BATCH``), each on the state the controller gives it, timed once the window is full
    (after ``n_ctx`` untimed samples: the eager step skips the empty slots before). The package cache is
    the caller's; compiled here whatever the batch."""
    torch.manual_seed(0)
    model = ContextualControllerModel(config).eval()
    out = {}
    for batch in batches:
        e = torch.full((batch,), 0.1)
        u = torch.tensor(config.u_nominal).expand(batch, config.n_inputs).contiguous()
        times = []
        fused = compiled_kernels() or EAGER_KERNELS
        for step, fixed_shape, kernels in (
            (CompiledStep(model, batch), True, EAGER_KERNELS),
            (model.step, False, EAGER_KERNELS),
            (model.step, False, fused),
        ):
            with torch.inference_mode():
                state, ts = model.start(u, fixed_shape=fixed_shape, kernels=kernels), []
                for _ in range(config.n_ctx + steps):
                    t0 = time.perf_counter()
                    step(e, u, state)
                    ts.append(time.perf_counter() - t0)
            times.append(statistics.median(ts[config.n_ctx :]) * 1e3)
        out[batch] = tuple(times)
    return out


def time_onnx(config: ControllerConfig, steps: int = 200) -> float:
    """Median ms per step at batch 1 of the ``ctxctrl export`` graph run by onnxruntime (one thread)."""
    import onnxruntime as ort

    from ctxctrl.controllers.contextual import save_model
    from ctxctrl.apps.export import export_onnx, initial_onnx_state

    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        save_model(ContextualControllerModel(config), f"{tmp}/c.pt")
        export_onnx(f"{tmp}/c.pt", f"{tmp}/c.onnx")
        so = ort.SessionOptions()
        so.intra_op_num_threads = so.inter_op_num_threads = 1
        session = ort.InferenceSession(f"{tmp}/c.onnx", so)
        meta = json.loads(Path(f"{tmp}/c.json").read_text())
    inputs = {**initial_onnx_state(meta, config.u_nominal), "e": np.array([0.1], np.float32)}
    ts = []
    for k in range(steps):
        t0 = time.perf_counter()
        u, keys, values, s, p, c = session.run(None, inputs)
        ts.append(time.perf_counter() - t0)
        inputs.update(
            u_prev=u, keys=keys, values=values, pid_sum=s, pid_prev=p, pid_origin=c, t=np.array(k + 1, np.int64)
        )
    return statistics.median(ts) * 1e3


def time_nmpc(horizon: int = 10, steps: int = 30) -> float:
    """Median ms per step of the oracle NMPC at batch 1 on the nominal plant (the cost to undercut)."""
    ctrl = oracle_nmpc(horizon)
    traj = closed_loop(ctrl, nominal_plant(), step_reference([(0, 25.0), (5, 22.0)], steps))
    return float(np.median(traj.step_time_s)) * 1e3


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
    shipped = ControllerConfig(n_layer=4, plant=EVAPORATOR)
    paper = ControllerConfig(plant=EVAPORATOR)
    print(f"one trivial torch op: {time_trivial_op():.1f} us (per-op overhead floor of this machine)")
    for batch in sorted({32, args.batch}):
        eps = time_training(shipped, batch, args.iters)
        print(
            f"training, shipped (4 layers), batch {batch}: {eps:.1f} closed-loop episodes/s "
            f"(target >= 200/s; the paper: about 0.1/s)"
        )
    eps = time_training(paper, args.batch, args.iters)
    print(f"training, paper (8 layers), batch {args.batch}: {eps:.1f} closed-loop episodes/s")
    for batch in (1, 32, args.batch):
        cached, full = time_rollouts(paper, batch)
        print(
            f"rollout + backward, paper model, batch {batch}, 100 samples: KV cache {cached:.2f} s, "
            f"full-prefix recompute {full:.2f} s -> {full / cached:.1f}x (target >= 10x)"
        )
    eps_c = time_training(shipped, args.batch, args.iters, compile=True)
    print(f"training, shipped (4 layers), batch {args.batch}, compile=True: {eps_c:.1f} episodes/s")
    long = dict(compile=True, length=400, stage=4)  # episodes of 4 x the context (the recipe's third step)
    windowed = time_training(shipped, args.batch // 2, args.iters, **long)
    with reading_every_written_slot():
        every = time_training(shipped, args.batch // 2, args.iters, **long)
    print(
        f"training, shipped, batch {args.batch // 2}, 400-s episodes, compile=True: {windowed:.1f} episodes/s "
        f"reading the last n_ctx slots, {every:.1f} reading every slot written -> {windowed / every:.2f}x"
    )
    nmpc = time_nmpc()
    print(f"NMPC oracle N_H=10, batch 1: {nmpc:.3f} ms per step (same run)")
    for label, cfg in (("shipped (4 layers)", shipped), ("paper (8 layers)", paper)):
        ms, _ = time_inference(cfg)
        print(
            f"contextual step, batch 1, {label}, eager: {ms:.3f} ms ({nmpc / ms:.1f}x faster than the NMPC; "
            f"target >= 10x, about <= 0.1 ms; the paper: 2.8 ms)"
        )
    with tempfile.TemporaryDirectory() as cache:  # an empty package cache: the first load compiles
        with mock.patch.dict(os.environ, {CACHE_ENV: cache}):
            ms, first = time_inference(shipped, compile=True)
            _, cached = time_inference(shipped, compile=True, steps=1, repeats=1)  # a new controller: from the cache
            print(
                f"contextual step, batch 1, shipped, compile=True (AOTInductor): {ms:.3f} ms ({nmpc / ms:.1f}x faster "
                f"than the NMPC; target >= 10x); first two steps incl. compiling {first:.1f} s, from the disk cache "
                f"{cached:.2f} s (target <= 30 s or cached)"
            )
            batches = time_batches(shipped, (8, 32, 128, 1000))
            for batch, (comp, eager, fused) in batches.items():
                print(
                    f"model step, shipped, {batch} episodes, window full: compiled {comp:.2f} ms, eager "
                    f"{eager:.2f} ms ({eager / comp:.2f}x), eager with fused attention {fused:.2f} ms "
                    f"({eager / fused:.2f}x)"
                )
    ms = time_onnx(shipped)
    print(f"contextual step, batch 1, shipped, ONNX Runtime (ctxctrl export): {ms:.3f} ms ({nmpc / ms:.1f}x the NMPC)")
    ms = min(batches[1000])  # the fastest of the three steps
    print(
        f"contextual step, 1000 plants in one batch, shipped, window full: {ms:.2f} ms = {ms * 1e3 / 1000:.2f} us "
        f"per plant-step (target <= 2 us)"
    )


if __name__ == "__main__":
    main()
