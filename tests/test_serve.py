"""ctxctrl serve against ctxctrl plant-server on localhost (a free port, accelerated, lockstep samples)."""

from __future__ import annotations

import asyncio
import copy
import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("asyncua")

import ctxctrl
from ctxctrl import plants
from ctxctrl.safe_io import json_lines
from ctxctrl.plant_server import PlantServer, tag_ids
from ctxctrl.serve import LoopLock, ServeLoop, limit_move, parse_config
from ctxctrl.simulate import closed_loop

EVAP = plants.get("evaporator")
PERIOD = 0.03  # wall seconds per sample: lockstep leaves the server ~25 ms to step after each write


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def table(port, log, **sections) -> dict:
    ids = tag_ids(EVAP)
    ids.pop("fault")
    t = {
        "server": {"endpoint": f"opc.tcp://127.0.0.1:{port}/ctxctrl/", "timeout_s": 2.0},
        "plant": {"class": "evaporator"},
        "tags": ids,
        "controller": {"name": "pid"},
        "limits": {"rate_per_s": 1e6},
        "loop": {
            "period_s": PERIOD,
            "log": str(log),
            "fallback_after": 4,
            "stale_after_s": 4 * PERIOD,
            "reconnect_initial_s": 0.05,
            "reconnect_max_s": 0.2,
        },
    }
    for name, values in sections.items():
        t.setdefault(name, {}).update(values)
    return t


async def run_loop(config, server: PlantServer, samples: int, controller=None, during=None):
    """Serve ``samples`` samples against ``server``; ``during(loop, server)`` runs beside (faults, operator)."""
    config = type(config)(**{**config.__dict__, "max_samples": samples})
    loop = ServeLoop(config, controller)
    async with server:
        sim = asyncio.create_task(server.run())
        side = asyncio.create_task(during(loop, server)) if during else None
        await loop.run()
        server.stop_event.set()
        await sim
        if side:
            await side
    return loop


def samples_of(log):
    return [r for r in json_lines(log) if "event" not in r]


async def wait_for_sample(loop, k):
    while loop.samples < k:
        await asyncio.sleep(0.002)


def check_limits(recs, config):
    """Every write inside the range and within the rate limit of the MVs it replaced."""
    for r in recs:
        if r["mv"] is not None:
            mv, before = np.array(r["mv"]), np.array(r["mv_read"])
            assert np.all(mv >= config.low - 1e-9) and np.all(mv <= config.high + 1e-9), r
            assert np.all(np.abs(mv - before) <= config.max_step * (1 + 1e-9) + 1e-9), r


# ------------------------------------------------------------------------------------------ equivalence


def test_pid_loop_equals_closed_loop(tmp_path):
    """300 samples against the plant server = closed_loop on the same plant. Tolerance 1e-6 %: the
    computation is the same float64 arithmetic; the one difference is the second MV (F200) on a Float (REAL)
    node, so the plant receives u0's F200 rounded to float32 (5e-7 kg/min off), whose effect on X2 over
    300 s is below 1e-7 %."""
    port, n = free_port(), 300
    config = parse_config(table(port, tmp_path / "loop.jsonl"))
    plant = EVAP.sample_plants(1, 0.05, seed=3)
    server = PlantServer(port=port, lockstep=True, theta=plant.theta, setpoints=[(0, 25.0), (100, 22.0), (200, 24.0)])
    asyncio.run(run_loop(config, server, n))
    recs = samples_of(config.log)
    assert len(recs) == n and all(r["status"] == "auto" for r in recs)
    r = np.where(np.arange(n) < 100, 25.0, np.where(np.arange(n) < 200, 22.0, 24.0))
    ref = closed_loop(ctxctrl.PID.nominal_tuned(), plant, r)
    np.testing.assert_allclose([x["pv"] for x in recs], ref.y[0], rtol=0, atol=1e-6)
    np.testing.assert_allclose([x["mv"] for x in recs], ref.u[0], rtol=0, atol=1e-4)


def test_contextual_loop_equals_closed_loop(tmp_path):
    """60 samples of the shipped contextual controller (eager; float32 inside: 1e-4 relative)."""
    port, n = free_port(), 60
    config = parse_config(table(port, tmp_path / "ctx.jsonl", controller={"name": "contextual", "compile": False}))
    plant = EVAP.sample_plants(1, 0.05, seed=4)
    server = PlantServer(port=port, lockstep=True, theta=plant.theta, setpoints=[(0, 25.0), (20, 23.0)])
    asyncio.run(run_loop(config, server, n))
    recs = samples_of(config.log)
    ref = closed_loop(ctxctrl.load_controller(), plant, np.where(np.arange(n) < 20, 25.0, 23.0))
    np.testing.assert_allclose([x["mv"] for x in recs], ref.u[0], rtol=1e-4)
    np.testing.assert_allclose([x["pv"] for x in recs], ref.y[0], rtol=1e-5)


# ------------------------------------------------------------------------------------------ faults


def test_server_killed_then_back_resumes_bumpless(tmp_path):
    port = free_port()
    config = parse_config(table(port, tmp_path / "kill.jsonl", limits={"rate_per_s": 2.0}))

    async def main():
        loop = ServeLoop(type(config)(**{**config.__dict__, "max_samples": 60}))
        server = PlantServer(port=port, lockstep=True, setpoints=[(0, 24.0)])
        await server.start()
        sim = asyncio.create_task(server.run())
        client = asyncio.create_task(loop.run())
        await wait_for_sample(loop, 20)
        server.stop_event.set()
        await sim
        await server.stop()  # the plant's server dies
        await asyncio.sleep(0.4)
        again = PlantServer(port=port, lockstep=True, setpoints=[(0, 24.0)])
        await again.start()
        for node, u in zip(again.n_mvs, (203.0, 210.0)):  # the MVs as the operator left them meanwhile
            vt = await node.read_data_type_as_variant_type()
            await node.write_value(again.ua.DataValue(again.ua.Variant(u, vt)))
        sim = asyncio.create_task(again.run())
        await client
        again.stop_event.set()
        await sim
        await again.stop()

    asyncio.run(main())
    rows = json_lines(config.log)
    events = [r.get("event") for r in rows]
    assert "disconnected" in events and events.count("connected") >= 2
    after = [r for r in rows[events.index("disconnected") :] if "event" not in r]
    first = after[0]
    assert first["mv_read"] == pytest.approx([203.0, 210.0], abs=1e-4)  # read, not remembered
    assert np.all(np.abs(np.array(first["mv"]) - [203.0, 210.0]) <= config.max_step + 1e-9)  # bumpless
    check_limits(samples_of(config.log), config)


@pytest.mark.parametrize("fault,why", [(1, "stale"), (2, "bad quality"), (3, "not a finite")])
def test_bad_pv_holds_then_falls_back(tmp_path, fault, why):
    port = free_port()
    config = parse_config(table(port, tmp_path / "stale.jsonl", loop={"fallback": "pid"}))

    async def during(loop, server):
        await wait_for_sample(loop, 10)
        await server.n_fault.write_value(fault, await server.n_fault.read_data_type_as_variant_type())
        await wait_for_sample(loop, 25)
        await server.n_fault.write_value(0, await server.n_fault.read_data_type_as_variant_type())

    asyncio.run(run_loop(config, PlantServer(port=port, lockstep=True), 40, during=during))
    recs = samples_of(config.log)
    bad = [r for r in recs if why in r["status"]]
    assert bad and all(r["mv"] is None for r in bad)  # held: nothing written
    holds = [r for r in bad if r["status"].startswith("hold")]
    assert 0 < len(holds) <= config.fallback_after
    assert any(r["status"].startswith("fallback pid:") for r in bad)
    back = [r for r in recs if r["k"] > bad[-1]["k"]]
    assert back and all(r["status"] == "fallback pid" and r["mv"] is not None for r in back)


def test_manual_tracks_operator_then_auto_is_bumpless(tmp_path):
    port = free_port()
    config = parse_config(table(port, tmp_path / "manual.jsonl", limits={"rate_per_s": 1.0}))

    async def during(loop, server):
        ua = server.ua
        await wait_for_sample(loop, 10)
        await server.n_mode.write_value(ua.DataValue(ua.Variant(False, ua.VariantType.Boolean)))
        await wait_for_sample(loop, 14)
        await server.n_mvs[0].write_value(ua.DataValue(ua.Variant(180.0, ua.VariantType.Double)))
        await wait_for_sample(loop, 25)
        await server.n_mode.write_value(ua.DataValue(ua.Variant(True, ua.VariantType.Boolean)))

    server = PlantServer(port=port, lockstep=True, setpoints=[(0, 23.0)])
    asyncio.run(run_loop(config, server, 40, during=during))
    recs = samples_of(config.log)
    manual = [r for r in recs if r["mode"] == "manual"]
    assert manual and all(r["mv"] is None and r["status"] == "manual" for r in manual)
    first_auto = next(r for r in recs if r["k"] > manual[-1]["k"])
    assert first_auto["mv_read"][0] == pytest.approx(180.0)
    assert abs(first_auto["mv"][0] - 180.0) <= config.max_step[0] + 1e-9
    check_limits(recs, config)


class Wild:
    """A controller that asks for the impossible: far outside the range, huge jumps, NaN."""

    name = "wild"

    def reset(self, batch_size, u_prev=None, plants=None):
        self.k = 0

    def step(self, r, y, u_prev=None, x=None):
        self.k += 1
        return np.array([[(-1) ** self.k * 1e6, np.nan if self.k % 3 == 0 else 1e9 * (-1) ** self.k]])


def test_nothing_writes_outside_range_or_faster_than_rate(tmp_path):
    port = free_port()
    config = parse_config(
        table(port, tmp_path / "wild.jsonl", limits={"rate_per_s": [3.0, 7.0], "low": [150.0, 100.0]})
    )
    asyncio.run(run_loop(config, PlantServer(port=port, lockstep=True), 30, controller=Wild()))
    recs = samples_of(config.log)
    nan = [r for r in recs if r["k"] % 3 == 2]  # every third answer holds a NaN: held, not written
    assert all(r["mv"] is None and "controller error" in r["status"] for r in nan)
    assert sum(r["mv"] is not None for r in recs) == 30 - len(nan)
    check_limits(recs, config)
    rng = np.random.default_rng(0)
    low, high, step = np.array([0.0, 10.0]), np.array([400.0, 300.0]), np.array([2.0, 5.0])
    last = np.array([200.0, 5.0])  # F200 found below its range: brought in at once
    for _ in range(2000):
        u = limit_move(rng.choice([np.nan, np.inf, -1e12, 1e12, 0.0]) + rng.normal(0, 1e3, 2), last, low, high, step)
        assert np.all(u >= low) and np.all(u <= high) and np.all(np.isfinite(u))
        assert np.all(np.abs(u - last) <= step + 1e-12) or np.any(last < low)
        last = u


# ------------------------------------------------------------------------------------------ config, lock


GOOD = table(4840, "serve.jsonl")
BAD = [
    ("server.endpoint", {"server": {"endpoint": "http://127.0.0.1:1/"}}),
    ("server.timeout_s", {"server": {"timeout_s": -1}}),
    ("server.nope", {"server": {"nope": 1}}),
    ("plant.class", {"plant": {"class": "boiler"}}),
    ("tags.pv", {"tags": {"pv": "not a node"}}),
    ("tags.sp", {"tags": {"sp": ""}}),
    ("tags.mvs", {"tags": {"mvs": ["ns=2;s=A"]}}),
    ("tags.mode", {"tags": {"mode": 3}}),
    ("tags.status", {"tags": {"status": "ns=x;s=1"}}),
    ("tags", {"tags": {"heartbeat": "ns=2;s=Loop.PV"}}),
    ("scaling.pv.gain", {"scaling": {"pv": {"gain": 0}}}),
    ("scaling.sp.unit", {"scaling": {"sp": {"unit": "kPa"}}}),
    ("scaling.mvs", {"scaling": {"mvs": [{}]}}),
    ("controller.name", {"controller": {"name": "nmpc-oracle-10"}}),
    ("controller.name", {"controller": {"name": "lqr"}}),
    ("controller.checkpoint", {"controller": {"checkpoint": "missing.pt"}}),
    ("controller.compile", {"controller": {"compile": "yes"}}),
    ("controller.constants.zz", {"controller": {"constants": {"zz": 1.0}}}),
    ("limits.rate_per_s", {"limits": {"rate_per_s": 0}}),
    ("limits.low", {"limits": {"low": [-1, 0]}}),
    ("limits.high", {"limits": {"high": [500, 400]}}),
    ("loop.period_s", {"loop": {"period_s": 0}}),
    ("loop.stale_after_s", {"loop": {"stale_after_s": "1"}}),
    ("loop.fallback_after", {"loop": {"fallback_after": 0}}),
    ("loop.fallback", {"loop": {"fallback": "shutdown"}}),
    ("loop.reconnect_initial_s", {"loop": {"reconnect_initial_s": 0}}),
    ("loop.reconnect_max_s", {"loop": {"reconnect_max_s": 0.01}}),
    ("loop.max_samples", {"loop": {"max_samples": -1}}),
    ("security.mode", {"server": {"endpoint": "opc.tcp://plant.example:4840/"}}),
    ("security.mode", {"security": {"mode": "Encrypt"}}),
    ("security.policy", {"security": {"policy": "Basic128Rsa15"}}),
    ("security.certificate", {"security": {"mode": "Sign"}}),
    ("security.private_key", {"security": {"mode": "SignAndEncrypt", "certificate": __file__}}),
    ("security.server_certificate", {"security": {"server_certificate": "nope.der"}}),
    ("security.username", {"security": {"password": "x"}}),
    ("security.password_env", {"security": {"username": "op", "password_env": "CTXCTRL_TEST_UNSET_VAR"}}),
]


def test_good_config_parses():
    config = parse_config(GOOD)
    assert config.max_step.tolist() == [1e6, 1e6] and config.security_mode == "None"


@pytest.mark.parametrize("key,change", BAD, ids=[f"{k}-{i}" for i, (k, _) in enumerate(BAD)])
def test_bad_config_names_the_key(key, change):
    t = copy.deepcopy(GOOD)
    for section, values in change.items():
        t.setdefault(section, {}).update(values)
    with pytest.raises(ValueError, match=f"config key {key.replace('.', '[.]')}"):
        parse_config(t)


def test_second_serve_refuses(tmp_path):
    log = tmp_path / "loop.jsonl"
    with LoopLock(log):
        with pytest.raises(ValueError, match="another ctxctrl serve runs this loop"):
            with LoopLock(log):
                pass
    with LoopLock(log):  # released with the first
        pass


@pytest.mark.slow
def test_commands_end_to_end(tmp_path):
    """Both commands as a user runs them: plant-server, serve, a second serve refused, SIGTERM stops cleanly."""
    import tomllib  # noqa: F401  (3.11+)

    port = free_port()
    t = table(port, tmp_path / "e2e.jsonl", loop={"period_s": 0.05})
    lines = []
    for section, values in t.items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in values.items()]
    cfg = tmp_path / "loop.toml"
    cfg.write_text("\n".join(lines) + "\n")
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    server = subprocess.Popen(
        [sys.executable, "-m", "ctxctrl", "plant-server", "--port", str(port), "--speed", "20"],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        assert "ctxctrl plant-server" in server.stdout.readline()
        first = subprocess.Popen(
            [sys.executable, "-m", "ctxctrl", "serve", "--config", str(cfg)],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        deadline = time.time() + 30
        while len(samples_of(t["loop"]["log"])) < 10 and time.time() < deadline:
            time.sleep(0.1)
        second = subprocess.run(
            [sys.executable, "-m", "ctxctrl", "serve", "--config", str(cfg)],
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert second.returncode == 2 and "another ctxctrl serve runs this loop" in second.stderr
        first.send_signal(signal.SIGTERM)
        out, err = first.communicate(timeout=30)
        assert first.returncode == 0, err
        rows = json_lines(t["loop"]["log"])
        assert rows[-1]["event"] == "stop" and len(samples_of(t["loop"]["log"])) >= 10
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(timeout=30)
