"""``ctxctrl plant-server --plant <class>``: an OPC UA server (asyncua) simulating one plant of a class.

It exposes the tags ``ctxctrl serve`` expects (:func:`tag_ids`; namespace ``urn:ctxctrl:plant-server``):
``Loop.PV`` (Double, the measured output with a source timestamp per sample), ``Loop.SP`` (Double),
``Loop.MV.<input>`` (the first input Double, the others Float: a REAL node, as many PLCs have), ``Loop.Mode``
(Boolean, true = auto), ``Loop.Status`` (String) and ``Loop.Heartbeat`` (Int64), both written by the
client, and ``Sim.Fault`` (Int32, for trials: 0 none, 1 PV frozen, 2 PV bad quality, 3 PV NaN).

Every sample (``ts / speed`` wall seconds, or, ``lockstep``, whenever the client's heartbeat moves) it
applies the MVs as they are through :func:`ctxctrl.sim.simulate.loop_step` (saturation, the plant's step, process
noise, the physical range) and publishes the new PV (plus measurement noise). Its plant is one member of
the class: nominal, or sampled with ``--perturbation`` and ``--seed``; noise ``--noise`` × the class's.

Until a client first writes an MV the plant **holds its initial state** (``x0``, the class's steady state)
and its clock: the PV is re-published every sample with a fresh timestamp, the set-point schedule has not
started. A plant that a controller has held at rest does not drift off before ``serve`` connects, as a
sampled member (``--perturbation``) would under the class's nominal inputs; the trial starts where the
loop starts. ``--start-open-loop`` (``wait_for_mv=False``) runs the plant from the start instead.
Set-points and their times are checked (:func:`check_setpoints`): finite, times >= 0 and distinct, values
inside the output's physical range.
"""

from __future__ import annotations

import asyncio
import signal
import time
from datetime import datetime, timezone

import numpy as np
import torch

from .. import plants as _plants
from ..core.validation import check_int, check_number
from ..sim.simulate import loop_step

__all__ = ["PlantServer", "tag_ids", "check_setpoints", "NAMESPACE", "FAULTS", "configure_parser", "run"]

NAMESPACE = "urn:ctxctrl:plant-server"
FAULTS = {0: "none", 1: "PV frozen", 2: "PV bad quality", 3: "PV NaN"}


def tag_ids(plant, ns: int = 2) -> dict:
    """Node ids of the server's tags: ``pv``, ``sp``, ``mvs`` (list), ``mode``, ``status``, ``heartbeat``,
    ``fault`` (the ``[tags]`` of a ``loop.toml``, ``fault`` aside) for the PlantClass ``plant``."""
    plant = _plants.require(plant, "tag_ids")
    return {
        "pv": f"ns={ns};s=Loop.PV",
        "sp": f"ns={ns};s=Loop.SP",
        "mvs": [f"ns={ns};s=Loop.MV.{name}" for name in plant.input_names],
        "mode": f"ns={ns};s=Loop.Mode",
        "status": f"ns={ns};s=Loop.Status",
        "heartbeat": f"ns={ns};s=Loop.Heartbeat",
        "fault": f"ns={ns};s=Sim.Fault",
    }


def check_setpoints(rows, plant, name: str = "setpoints") -> list:
    """The set-point schedule ``rows`` sorted by time, checked.

    Parameters
    ----------
    rows : sequence of (float, float)
        ``[(time [s of plant time], SP [output unit]), ...]``.
    plant : PlantClass
        The class whose output the set-points are for.
    name : str
        The option or argument named in a refusal (``--setpoints`` for the CLI).

    Returns
    -------
    list of (float, float)
        The rows sorted by time.

    Raises
    ------
    ValueError
        A time not a finite number >= 0, two set-points at one time, or an SP not a finite number inside the
        output's physical range; the message names ``name``, the value and what is allowed.
    """
    plant = _plants.require(plant, "check_setpoints")
    out, y = [], plant.output
    for row in rows:
        if not isinstance(row, (tuple, list)) or len(row) != 2:
            raise ValueError(f"{name} takes (time, value) pairs; got {row!r}")
        t, v = row
        t = check_number(f"{name}: a set-point's time [s of plant time]", t, 0.0)
        v = check_number(f"{name}: the {y.name} set-point at {t:g} s [{y.unit}]", v, y.low, y.high)
        out.append((t, v))
    out.sort()
    for (t0, _), (t1, _) in zip(out, out[1:]):
        if t0 == t1:
            raise ValueError(f"{name} gives two set-points at {t0:g} s; allowed: one per time")
    return out


class PlantServer:
    """One simulated plant behind an asyncua server on ``opc.tcp://host:port/ctxctrl/``.

    ``await start()``, then ``await run()`` (until ``stop_event`` or ``samples``), ``await stop()``.
    ``setpoints``: ``[(time [s of plant time], SP), ...]`` applied when their sample comes (the first one
    at start; default the class's output at ``x0``; :func:`check_setpoints`). ``wait_for_mv``: hold the
    initial state and the plant's clock until a client first writes an MV (the module's docstring).
    """

    def __init__(
        self,
        plant,
        *,
        seed=None,
        perturbation: float = 0.0,
        noise: float = 0.0,
        speed: float = 1.0,
        port: int = 4840,
        host: str = "127.0.0.1",
        lockstep: bool = False,
        setpoints=None,
        theta=None,
        wait_for_mv: bool = True,
    ):
        self.plant = _plants.require(plant, "PlantServer")
        self.speed = check_number("speed", speed, 0, low_open=True)
        check_number("noise", noise, 0)
        self.port = check_int("port", port, 1, 65535)
        self.host, self.lockstep = host, lockstep
        if theta is None:
            batch = self.plant.nominal_plant(1) if not perturbation else self.plant.sample_plants(1, perturbation, seed)
            theta = batch.theta
        self.theta = torch.tensor(np.asarray(theta, dtype=float).reshape(1, -1))
        self.noise = self.plant.noise.scaled(noise)
        self.rng = np.random.default_rng(seed)
        self.x = torch.as_tensor(self.plant.x0, dtype=torch.float64).reshape(1, -1).clone()
        y0 = float(self.plant.x0[self.plant.output_index])
        self.setpoints = check_setpoints(setpoints or [(0.0, y0)], self.plant)
        self.wait_for_mv = bool(wait_for_mv)
        self.engaged = not self.wait_for_mv  #: a client has written an MV (the plant runs)
        self.k = 0
        self.endpoint = f"opc.tcp://{host}:{self.port}/ctxctrl/"
        self.stop_event = asyncio.Event()
        self.server = None

    async def start(self) -> None:
        from asyncua import Server, ua

        self.ua = ua
        server = Server()
        await server.init()
        server.set_endpoint(self.endpoint)
        server.set_server_name(f"ctxctrl plant server ({self.plant.name})")
        server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
        ns = await server.register_namespace(NAMESPACE)
        ids = tag_ids(self.plant, ns)
        loop = await server.nodes.objects.add_object(f"ns={ns};s=Loop", "Loop")
        sim = await server.nodes.objects.add_object(f"ns={ns};s=Sim", "Sim")
        Double, Float = ua.VariantType.Double, ua.VariantType.Float
        y0 = self._measure()
        self.n_pv = await loop.add_variable(ids["pv"], "PV", y0, varianttype=Double)
        self.n_sp = await loop.add_variable(ids["sp"], "SP", float(self.setpoints[0][1]), varianttype=Double)
        self.n_mvs = []
        for i, (node_id, u) in enumerate(zip(ids["mvs"], self.plant.u0)):
            vt = Double if i == 0 else Float
            self.n_mvs.append(await loop.add_variable(node_id, self.plant.input_names[i], float(u), varianttype=vt))
        self.n_mode = await loop.add_variable(ids["mode"], "Mode", True, varianttype=ua.VariantType.Boolean)
        self.n_status = await loop.add_variable(ids["status"], "Status", "", varianttype=ua.VariantType.String)
        self.n_heartbeat = await loop.add_variable(ids["heartbeat"], "Heartbeat", 0, varianttype=ua.VariantType.Int64)
        self.n_fault = await sim.add_variable(ids["fault"], "Fault", 0, varianttype=ua.VariantType.Int32)
        for node in (self.n_sp, *self.n_mvs, self.n_mode, self.n_status, self.n_heartbeat, self.n_fault):
            await node.set_writable()
        self.server = server
        mv_ids = {n.nodeid for n in self.n_mvs}

        def on_write(event, _dispatcher):
            if any(w.NodeId in mv_ids for w in event.request_params.NodesToWrite):
                self.engaged = True

        from asyncua.common.callback import CallbackType

        server.subscribe_server_callback(CallbackType.PostWrite, on_write)
        await self._publish(y0)
        await server.start()

    def _measure(self) -> float:
        y = float(self.x[0, self.plant.output_index])
        if self.noise.measurement_var > 0:
            y += self.noise.measurement_var**0.5 * float(self.rng.standard_normal())
        return y

    async def _publish(self, y: float) -> None:
        ua = self.ua
        fault = await self.n_fault.read_value()
        if fault == 1:
            return  # frozen: value and timestamp stay
        status = ua.StatusCode(ua.StatusCodes.BadSensorFailure if fault == 2 else ua.StatusCodes.Good)
        now = datetime.now(timezone.utc)
        value = float("nan") if fault == 3 else y
        await self.server.write_attribute_value(
            self.n_pv.nodeid,
            ua.DataValue(
                ua.Variant(value, ua.VariantType.Double), StatusCode=status, SourceTimestamp=now, ServerTimestamp=now
            ),
        )

    async def step(self) -> None:
        """One sample: the MVs as they are now act on the plant for ``ts``; then the new PV (and SP). Before a
        client's first MV write (``wait_for_mv``) the plant holds: the same state, the PV re-published."""
        if not self.engaged:
            await self._publish(self._measure())
            return
        u = torch.tensor([[float(await n.read_value()) for n in self.n_mvs]], dtype=torch.float64)
        w = None
        sd = self.noise.process_sd(self.plant.n_states)
        if np.any(sd > 0):
            w = torch.as_tensor(sd * self.rng.standard_normal(self.plant.n_states)).reshape(1, -1)
        _, self.x, _ = loop_step(self.plant, self.x, u, self.theta, w)
        self.k += 1
        for t, sp in self.setpoints:
            if abs(t / self.plant.ts - self.k) < 0.5:
                await self.n_sp.write_value(self.ua.DataValue(self.ua.Variant(float(sp), self.ua.VariantType.Double)))
        await self._publish(self._measure())

    async def run(self, samples: int | None = None) -> None:
        """Simulate until ``stop_event`` (or ``samples`` samples)."""
        period = self.plant.ts / self.speed
        due = time.perf_counter() + period
        last_hb = await self.n_heartbeat.read_value()
        while not self.stop_event.is_set() and (samples is None or self.k < samples):
            if self.lockstep:
                hb = await self.n_heartbeat.read_value()
                if hb == last_hb:
                    await asyncio.sleep(0.001)
                    continue
                last_hb = hb
                await self.step()
                continue
            await asyncio.sleep(max(0.0, due - time.perf_counter()))
            await self.step()
            due += period

    async def stop(self) -> None:
        if self.server is not None:
            await self.server.stop()
            self.server = None

    async def __aenter__(self):
        await self.start()
        return self

    async def __aexit__(self, *exc):
        await self.stop()


def _setpoints(text: str, plant):
    rows = []
    for item in filter(None, (s.strip() for s in text.split(","))):
        try:
            t, v = (float(p) for p in item.split(":"))
        except ValueError:
            raise ValueError(f"--setpoints takes time:value pairs such as 0:25,30:21; got {item!r}") from None
        rows.append((t, v))
    return check_setpoints(rows, plant, "--setpoints") if rows else rows


def configure_parser(p) -> None:
    p.add_argument("--plant", default=_plants.DEFAULT, help=f"plant class (default {_plants.DEFAULT})")
    p.add_argument("--seed", type=int, default=None, help="seed of the sampled plant and of the noise")
    p.add_argument("--perturbation", type=float, default=0.0, help="constants drawn within ± this share (0: nominal)")
    p.add_argument("--noise", type=float, default=0.0, help="noise as a multiple of the class's (0: none)")
    p.add_argument("--speed", type=float, default=1.0, help="N x faster than real time (default 1)")
    p.add_argument("--port", type=int, default=4840, help="TCP port on 127.0.0.1 (default 4840)")
    p.add_argument("--setpoints", default="", help="SP steps as time:value pairs [s of plant time], e.g. 0:25,30:21")
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="advance one sample per heartbeat of the client (timing-free trials and tests) instead of the clock",
    )
    p.add_argument(
        "--start-open-loop",
        action="store_true",
        help="run the plant from the start under its initial inputs (default: hold x0 until a client writes an MV)",
    )


def run(args) -> int:
    cls = _plants.get(args.plant)  # the edge: --plant turned into the class once
    server = PlantServer(
        cls,
        seed=args.seed,
        perturbation=args.perturbation,
        noise=args.noise,
        speed=args.speed,
        port=args.port,
        lockstep=args.lockstep,
        setpoints=_setpoints(args.setpoints, cls) or None,
        wait_for_mv=not args.start_open_loop,
    )

    async def main():
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, server.stop_event.set)
        async with server:
            print(
                f"ctxctrl plant-server: {server.plant.name} on {server.endpoint} "
                f"({'lockstep' if server.lockstep else f'{server.speed:g} x real time'})",
                flush=True,
            )
            await server.run()

    asyncio.run(main())
    return 0
