"""ctxctrl serve against ctxctrl plant-server on localhost (a free port, accelerated, lockstep samples), against a
hostile OPC UA server (``tests/opcua_hostile.py``) and a fake one (property tests of the MV guard and of the
whole sample, ``hypothesis``); the config check; plant-server's set-point checks and held start."""

from __future__ import annotations

import asyncio
import copy
import dataclasses
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from datetime import datetime, timedelta, timezone

import numpy as np
import pytest

pytest.importorskip("asyncua")
from asyncua import ua  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import ctxctrl
from ctxctrl import plants
from ctxctrl.core.safe_io import json_lines
from ctxctrl.apps.plant_server import PlantServer, tag_ids
from ctxctrl.apps.live import read_serve_log
from ctxctrl.apps.serve.config import parse_config
from ctxctrl.apps.serve.guard import INT_RANGES, GuardRefused, MVGuard, Scale
from ctxctrl.apps.serve.lock import LoopLock
from ctxctrl.apps.serve.loop import ConfigurationError, ServeLoop
from ctxctrl.apps.serve.requests import parse_request, request_path, write_request
from ctxctrl.sim.simulate import closed_loop

from opcua_hostile import HostileServer  # noqa: E402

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
    server = PlantServer(
        port=port, lockstep=True, theta=plant.theta, setpoints=[(0, 25.0), (100, 22.0), (200, 24.0)], plant=EVAP
    )
    asyncio.run(run_loop(config, server, n))
    recs = samples_of(config.log)
    assert len(recs) == n and all(r["status"] == "auto" for r in recs)
    r = np.where(np.arange(n) < 100, 25.0, np.where(np.arange(n) < 200, 22.0, 24.0))
    ref = closed_loop(ctxctrl.PID.nominal_tuned(plant=EVAP), plant, r)
    np.testing.assert_allclose([x["pv"] for x in recs], ref.y[0], rtol=0, atol=1e-6)
    np.testing.assert_allclose([x["mv"] for x in recs], ref.u[0], rtol=0, atol=1e-4)


def test_contextual_loop_equals_closed_loop(tmp_path):
    """60 samples of the shipped contextual controller (eager; float32 inside: 1e-4 relative)."""
    port, n = free_port(), 60
    config = parse_config(table(port, tmp_path / "ctx.jsonl", controller={"name": "contextual", "compile": False}))
    plant = EVAP.sample_plants(1, 0.05, seed=4)
    server = PlantServer(port=port, lockstep=True, theta=plant.theta, setpoints=[(0, 25.0), (20, 23.0)], plant=EVAP)
    asyncio.run(run_loop(config, server, n))
    recs = samples_of(config.log)
    ref = closed_loop(ctxctrl.load_controller(plant=EVAP), plant, np.where(np.arange(n) < 20, 25.0, 23.0))
    np.testing.assert_allclose([x["mv"] for x in recs], ref.u[0], rtol=1e-4)
    np.testing.assert_allclose([x["pv"] for x in recs], ref.y[0], rtol=1e-5)


# ------------------------------------------------------------------------------------------ faults


def test_server_killed_then_back_resumes_bumpless(tmp_path):
    port = free_port()
    config = parse_config(table(port, tmp_path / "kill.jsonl", limits={"rate_per_s": 2.0}))

    async def main():
        loop = ServeLoop(type(config)(**{**config.__dict__, "max_samples": 60}))
        server = PlantServer(port=port, lockstep=True, setpoints=[(0, 24.0)], plant=EVAP)
        await server.start()
        sim = asyncio.create_task(server.run())
        client = asyncio.create_task(loop.run())
        await wait_for_sample(loop, 20)
        server.stop_event.set()
        await sim
        await server.stop()  # the plant's server dies
        await asyncio.sleep(0.4)
        again = PlantServer(port=port, lockstep=True, setpoints=[(0, 24.0)], plant=EVAP)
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

    asyncio.run(run_loop(config, PlantServer(port=port, lockstep=True, plant=EVAP), 40, during=during))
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

    server = PlantServer(port=port, lockstep=True, setpoints=[(0, 23.0)], plant=EVAP)
    asyncio.run(run_loop(config, server, 40, during=during))
    recs = samples_of(config.log)
    manual = [r for r in recs if r["mode"] == "manual"]
    assert manual and all(r["mv"] is None and r["status"] == "manual" for r in manual)
    first_auto = next(r for r in recs if r["k"] > manual[-1]["k"])
    assert first_auto["mv_read"][0] == pytest.approx(180.0)
    assert abs(first_auto["mv"][0] - 180.0) <= config.max_step[0] + 1e-9
    check_limits(recs, config)


def test_operator_requests_switch_to_manual_and_write_a_setpoint_naming_the_user(tmp_path):
    """Issue 35 items 2 and 5: the Live page writes a request, the loop (not the page) applies it: an operator's
    manual writes no MV, back to auto is bumpless, a requested SP is written once to the SP tag and then read
    back; the log names who asked; a bad or an old request is refused with why; a loop without
    ``requests = true`` ignores the file."""
    port = free_port()
    log = tmp_path / "req.jsonl"
    config = parse_config(table(port, log, loop={"requests": True}, limits={"rate_per_s": 1.0}))
    write_request(log, "yesterday@plant", "manual", plant=EVAP, now=1.0)  # left from before: refused, never applied

    async def during(loop, server):
        await wait_for_sample(loop, 5)
        write_request(log, "ana@plant", "manual", plant=EVAP)
        await wait_for_sample(loop, 12)
        request_path(log).write_text('{"user": "ana@plant", "mode": "auto", "setpoint": 99.0}')
        await wait_for_sample(loop, 15)
        write_request(log, "bo@plant", "auto", 22.0, plant=EVAP)

    server = PlantServer(port=port, lockstep=True, setpoints=[(0, 23.0)], plant=EVAP)
    asyncio.run(run_loop(config, server, 40, during=during))
    recs = json_lines(log)
    start = next(r for r in recs if r.get("event") == "start")
    assert start["requests"] is True
    events = [r for r in recs if "event" in r]
    refused = [e for e in events if e["event"] == "request refused"]
    assert refused[0]["user"] == "yesterday@plant" and "before this loop started" in refused[0]["error"]
    assert "set-point range [20, 25]" in refused[1]["error"] and "99" in refused[1]["error"]
    asked = [e for e in events if e["event"] == "request"]
    assert [(e["user"], e["mode"], e["setpoint"]) for e in asked] == [
        ("ana@plant", "manual", None),
        ("bo@plant", "auto", 22.0),
    ]
    written = [e for e in events if e["event"] == "set-point written"]
    assert len(written) == 1 and written[0]["user"] == "bo@plant" and written[0]["id"] == asked[1]["id"]
    samples = [r for r in recs if "event" not in r]
    manual = [r for r in samples if r["mode"] == "manual"]
    assert manual and all(r["mv"] is None and r["status"] == "manual (requested by ana@plant)" for r in manual)
    assert all(r["mode"] == "auto" for r in samples if r["k"] < 5)
    after = [r for r in samples if r["k"] > manual[-1]["k"]]
    assert (
        after
        and after[0]["mv"] is not None
        and abs(after[0]["mv"][0] - after[0]["mv_read"][0]) <= config.max_step[0] + 1e-9
    )
    assert samples[-1]["sp"] == pytest.approx(22.0) and samples[-1]["mode"] == "auto"
    check_limits(samples, config)

    port = free_port()  # the same file beside a loop that does not read requests: nothing changes
    off = parse_config(table(port, tmp_path / "off.jsonl"))
    write_request(off.log, "ana@plant", "manual", 22.0, plant=EVAP)
    asyncio.run(run_loop(off, PlantServer(port=port, lockstep=True, setpoints=[(0, 23.0)], plant=EVAP), 8))
    recs = json_lines(off.log)
    assert "requests" not in recs[0] and not [
        r for r in recs if str(r.get("event", "")).startswith(("request", "set-"))
    ]
    assert all(r["mode"] == "auto" and r["sp"] == pytest.approx(23.0) for r in recs if "event" not in r)


def test_a_request_is_checked_before_it_is_written():
    with pytest.raises(ValueError, match=r"mode must be one of auto, manual"):
        parse_request({"user": "ana", "mode": "off"}, plant=EVAP)
    with pytest.raises(ValueError, match=r"set-point range \[20, 25\] %"):
        parse_request({"user": "ana", "setpoint": 26.0}, plant=EVAP)
    with pytest.raises(ValueError, match="user must name who asks"):
        parse_request({"user": " ", "mode": "auto"}, plant=EVAP)
    with pytest.raises(ValueError, match="'valve' unknown"):
        parse_request({"user": "ana", "valve": 1}, plant=EVAP)
    assert parse_request({"user": "ana", "setpoint": 21}, plant=EVAP).setpoint == 21.0
    assert parse_config(table(4840, "x.jsonl")).requests is False
    with pytest.raises(ValueError, match="loop.requests"):
        parse_config(table(4840, "x.jsonl", loop={"requests": "yes"}))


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
    asyncio.run(run_loop(config, PlantServer(port=port, lockstep=True, plant=EVAP), 30, controller=Wild()))
    recs = samples_of(config.log)
    nan = [r for r in recs if r["k"] % 3 == 2]  # every third answer holds a NaN: held, not written
    assert all(r["mv"] is None and "controller error" in r["status"] for r in nan)
    assert sum(r["mv"] is not None for r in recs) == 30 - len(nan)
    check_limits(recs, config)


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
    ("loop.config_error_tries", {"loop": {"config_error_tries": 0}}),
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
    assert config.max_step.tolist() == [1e6 * PERIOD] * 2 and config.security_mode == "None"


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


# ------------------------------------------------------------------------------------------ the MV guard

HOSTILE_FLOATS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([np.nan, np.inf, -np.inf, 1e308, -1e308, 5e-324, -5e-324, 2.2e-308, 0.0, -0.0]),
    st.floats(-1e3, 1e3),
)
NODE_TYPES = st.sampled_from(["Double", "Float", "Int16", "UInt16", "Int32", "Byte", "Int64"])
SCALES = st.builds(
    Scale,
    gain=st.one_of(
        st.sampled_from([1.0, -1.0, 0.1, 10.0, 1e-320, 1e-300, 1e300, 5e-324, -2.5]),
        st.floats(-1e6, 1e6).filter(lambda g: g != 0),
    ),
    offset=st.one_of(st.sampled_from([0.0, -100.0, 1e300, -1e308, 1e16]), st.floats(-1e6, 1e6)),
)


def check_write(value, vt, scale, read_eng, low, high, step):
    """One MV value the guard let through, as its node holds it: typed, finite, in range, within the rate."""
    if vt in INT_RANGES:
        assert isinstance(value, int) and INT_RANGES[vt][0] <= value <= INT_RANGES[vt][1]
    else:
        assert isinstance(value, float) and np.isfinite(value)
        if vt == "Float":
            assert float(np.float32(value)) == value
    eng = scale.to_eng(value)
    assert np.isfinite(eng) and low <= eng <= high, (value, eng, low, high)
    if low <= read_eng <= high:
        assert abs(eng - read_eng) <= step, (eng, read_eng, step)
    return eng


@settings(max_examples=300, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    scales=st.lists(SCALES, min_size=2, max_size=2),
    types=st.lists(NODE_TYPES, min_size=2, max_size=2),
    period=st.sampled_from([0.001, 0.03, 0.2, 1.0, 15.0]) | st.floats(1e-3, 100.0),
    rate=st.lists(st.floats(1e-3, 1e3), min_size=2, max_size=2),
    steps=st.lists(
        st.tuples(
            st.lists(HOSTILE_FLOATS, min_size=2, max_size=2),  # the controller's request
            st.lists(HOSTILE_FLOATS | st.integers(-(2**70), 2**70), min_size=2, max_size=2),  # MVs read, raw
            st.sampled_from([0.0, 1e-9, 0.01, 0.2, 1.0, 1e6]) | st.floats(0, 50),  # wall seconds since
        ),
        min_size=1,
        max_size=12,
    ),
)
def test_guard_never_approves_a_wrong_value(scales, types, period, rate, steps):
    """Whatever the controller asks, the server reads back and the scaling: every approved value is finite,
    of its node's type, inside [low, high] and within rate x wall seconds (at most a period) of the MV read."""
    low, high = np.array([10.0, 0.0]), np.array([390.0, 400.0])
    guard = MVGuard(low, high, rate, period, scales, types)
    now, last = 100.0, None
    for u, raw_read, dt in steps:
        now += dt
        read = np.array([s.to_eng(r) for s, r in zip(scales, raw_read)])
        step = np.array(rate) * (period if last is None else min(now - last, period))
        try:
            approved = guard.approve(u, read, now)
        except GuardRefused:
            continue
        assert np.all(np.isfinite(read))  # a non-finite MV read is never moved from
        last = now
        for i in range(2):
            eng = check_write(approved.raw[i], types[i], scales[i], read[i], low[i], high[i], step[i])
            assert eng == approved.eng[i]


def test_guard_never_steps_past_an_integer_nodes_range():
    """Found by the loop's property test: with gain -2.5 and offset -1 the input range [0, 400] is raw [-160.4,
    -0.4], none of it a UInt16 value. Stepping inwards from 0 must not reach -1 (raw -1 is eng 1.5, in range, but no
    UInt16 node holds it): the guard writes nothing to that MV."""
    scale = Scale(gain=-2.5, offset=-1.0)
    guard = MVGuard([0.0, 0.0], [400.0, 400.0], [3.0, 3.0], 0.01, [scale, scale], types=["UInt16", "Double"])
    with pytest.raises(GuardRefused, match="UInt16"):
        guard.approve(np.array([0.0, 0.0]), np.array([-1.0, -1.0]), 0.0)
    signed = MVGuard([0.0], [400.0], [3.0], 0.01, [scale], types=["Int16"])  # an Int16 node holds -1: approved
    approved = signed.approve(np.array([0.0]), np.array([-1.0]), 0.0)
    assert approved.raw[0] == -1 and approved.eng[0] == 1.5


def test_guard_rate_is_per_wall_second():
    """period_s 0.2 and 5 kPa/s: 1 kPa per sample (the class's ts of 1 s gave 5, i.e. 25 kPa per wall second)."""
    guard = MVGuard([0, 0], [400, 400], [5.0, 5.0], 0.2, [Scale(), Scale()])
    u, t = np.array([200.0, 200.0]), 0.0
    for _ in range(5):  # one wall second
        t += 0.2
        u = guard.approve([400.0, 0.0], u, t).eng
    assert u.tolist() == pytest.approx([205.0, 195.0])
    assert guard.approve([400.0, 0.0], u, t + 0.05).eng.tolist() == pytest.approx([205.25, 194.75])  # early: less
    assert guard.approve([400.0, 0.0], u, t + 60).eng.tolist() == pytest.approx([206.0, 194.0])  # late: one period


class FakeClient:
    """An OPC UA client whose server answers ``reads`` (a list of DataValues per sample) and takes any write."""

    def __init__(self, reads):
        self.reads, self.written = list(reads), []

    async def read_attributes(self, nodes):
        return self.reads.pop(0)

    async def write_values(self, nodes, values, raise_on_partial_error=True):
        self.written.append(dict(zip(nodes, values)))
        return [ua.StatusCode(ua.StatusCodes.Good) for _ in nodes]


class Hostile:
    """A controller answering a scripted list of requests (any shape, any value) or raising."""

    name = "hostile"

    def __init__(self, answers):
        self.answers = list(answers)

    def reset(self, batch_size, u_prev=None, plants=None):
        pass

    def step(self, r, y, u_prev=None, x=None):
        answer = self.answers.pop(0) if self.answers else None
        if answer is None:
            raise RuntimeError("controller failed")
        return answer


def dv(value, vt=None, good=True, stamp=None):
    vt = vt or {bool: "Boolean", str: "String", int: "Int64"}.get(type(value), "Double")
    status = ua.StatusCode(ua.StatusCodes.Good if good else ua.StatusCodes.BadSensorFailure)
    return ua.DataValue(ua.Variant(value, ua.VariantType[vt]), StatusCode=status, SourceTimestamp=stamp)


@settings(max_examples=60, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    scale=SCALES,
    types=st.lists(NODE_TYPES, min_size=2, max_size=2),
    period=st.sampled_from([0.01, 0.2, 1.0]),
    samples=st.lists(
        st.tuples(
            HOSTILE_FLOATS | st.text(max_size=3) | st.booleans(),  # PV
            HOSTILE_FLOATS,  # SP
            st.lists(HOSTILE_FLOATS | st.integers(-(2**40), 2**40), min_size=2, max_size=2),  # MVs, raw
            st.sampled_from([True, False, 1.0, np.nan, "auto"]),  # mode
            st.one_of(st.none(), st.lists(HOSTILE_FLOATS, min_size=1, max_size=3)),  # the controller
            st.floats(0, 5),  # wall seconds to the next sample
        ),
        min_size=1,
        max_size=8,
    ),
)
def test_loop_never_writes_a_wrong_value(tmp_path_factory, scale, types, period, samples):
    """The loop's whole sample (read, decide, guard, write) against a fake server answering anything, a
    controller answering anything, hostile scalings (bypassing the config check), periods and clocks."""
    log = tmp_path_factory.mktemp("prop") / "loop.jsonl"
    base = parse_config(table(4840, log, loop={"period_s": period}, limits={"rate_per_s": [3.0, 40.0]}))
    config = dataclasses.replace(base, mv_scales=(scale, Scale(unit="kg/min")), period_s=period)
    clock = [50.0]
    loop = ServeLoop(config, Hostile([s[4] for s in samples]), clock=lambda: clock[0])
    stamp = datetime(2026, 1, 1, tzinfo=timezone.utc)
    reads = []
    for k, (pv, sp, mvs, mode, _, _) in enumerate(samples):
        mv_dvs = [dv(v, "Double" if isinstance(v, float) else "Int64") for v in mvs]
        reads.append([dv(pv, stamp=stamp + timedelta(seconds=k)), dv(sp), *mv_dvs, dv(mode)])
    client = FakeClient(reads)
    loop._bind(client, [t for _, t, _ in loop.tags], [*"Double Double".split(), *types, "Boolean", "String", "Int64"])
    loop.restart = True
    last = None
    for k, (_, _, mvs, _, _, dt) in enumerate(samples):
        loop._log(asyncio.run(loop._sample(k, 0.0)))
        written = client.written[-1]
        mv_values = [written.get(n) for n in config.mvs]
        read = [s.to_eng(float(v)) if not isinstance(v, str) else np.nan for s, v in zip(config.mv_scales, mvs)]
        if all(v is None for v in mv_values):
            step = None
        else:
            assert all(v is not None for v in mv_values)
            assert np.all(np.isfinite(read))
            step = config.rate_per_s * (period if last is None else min(clock[0] - last, period))
            for i, v in enumerate(mv_values):
                assert v.Value.VariantType.name == types[i]
                limits = config.low[i], config.high[i], step[i]
                check_write(v.Value.Value, types[i], config.mv_scales[i], read[i], *limits)
            last = clock[0]
        assert written[config.status].Value.VariantType == ua.VariantType.String
        clock[0] += dt
    rows = json_lines(log)  # every line valid JSON (json_lines drops non-finite or garbled lines)
    assert len(rows) == len(samples)
    assert len(read_serve_log(log)[0]) == len(samples)


# ------------------------------------------------------------------------------------------ a hostile server


def hostile_config(server, log, **sections):
    t = table(server.port, log, **sections)
    t["server"]["endpoint"] = server.endpoint
    t["tags"] = server.tags()
    t["loop"].update(sections.get("loop", {}))
    return parse_config(t)


async def serve_hostile(server, config, samples, during=None, controller=None):
    """``samples`` samples of ``config`` against the started ``server``; ``during(loop)`` runs beside."""
    loop = ServeLoop(dataclasses.replace(config, max_samples=samples), controller)
    side = asyncio.create_task(during(loop)) if during else None
    try:
        await loop.run()
    finally:
        if side:
            side.cancel() if not side.done() else None
            try:
                await side
            except asyncio.CancelledError:
                pass
    return loop


def test_hostile_pvs_are_bad_held_then_fallback(tmp_path):
    """NaN, ±inf, 1e300, -1e6 (X2 is a percentage), a string, a boolean, bad quality, a frozen timestamp: each
    a bad PV (nothing written to the MVs), the fallback after fallback_after; every line valid JSON."""
    hostile = [np.nan, np.inf, -np.inf, 1e300, -1e6, 0.0, 100.5, "12.5", True]
    server = HostileServer()
    config = hostile_config(server, tmp_path / "pv.jsonl", loop={"fallback": "pid", "stale_after_s": 0.15})

    async def during(loop):
        await wait_for_sample(loop, 4)
        for value in hostile:
            await server.set("pv", value)
            await wait_for_sample(loop, loop.samples + 2)
        await server.set("pv", 24.0, status=ua.StatusCodes.BadSensorFailure)
        await wait_for_sample(loop, loop.samples + 2)
        await server.set("pv", 24.0)
        server.frozen = True
        await wait_for_sample(loop, loop.samples + 12)
        server.frozen = False

    async def main():
        async with server:
            return await serve_hostile(server, config, 50, during)

    loop = asyncio.run(main())
    recs = samples_of(config.log)
    assert len(recs) == 50 and loop.reconnects == 0
    bad = [r for r in recs if r["pv"] is None]
    assert bad and all(r["mv"] is None for r in bad)
    text = " | ".join(r["status"] for r in bad)
    for why in (
        "(nan)",
        "(inf)",
        "(-inf)",
        "1e+300 % outside X2",
        "-1e+06 % outside",
        "0 % outside",
        "100.5 %",
        "not a number (str 12.5)",
        "not a number (bool True)",
        "bad quality (BadSensorFailure)",
        "stale",
    ):
        assert why in text, why
    assert any(r["status"].startswith("fallback pid:") for r in bad)
    written = [r for r in recs if r["mv"] is not None]
    assert len(server.mv_writes(0)) == len(written)  # what the server received: exactly the approved writes
    frame, events = read_serve_log(config.log)
    assert len(frame) == 50 and frame["held"].sum() == len(recs) - len(written)
    assert "period_s 0.03 s differs from the evaporator's ts 1 s" in events[0]["note"]  # said at start


def test_mv_outside_range_or_nan_is_handled_without_reconnecting(tmp_path):
    """P100 at 1000 kPa (range 0-400) when serve connects: brought to 400 at once, then rate-limited from there;
    F200 set to -50 later: brought to 0; P100 NaN: held (status and heartbeat still written), then resumed
    bumpless from the operator's value; serve never reconnects or exits."""
    server = HostileServer(values={"mvs[0]": 1000.0, "sp": 23.0})
    config = hostile_config(server, tmp_path / "mv.jsonl", limits={"rate_per_s": [2.0, 2.0]})

    async def during(loop):
        await wait_for_sample(loop, 8)
        await server.set("mvs[1]", -50.0)
        await wait_for_sample(loop, loop.samples + 4)
        await server.set("mvs[0]", np.nan)
        await wait_for_sample(loop, loop.samples + 6)
        await server.set("mvs[0]", 250.0)

    async def main():
        async with server:
            return await serve_hostile(server, config, 30, during)

    loop = asyncio.run(main())
    recs = samples_of(config.log)
    assert len(recs) == 30 and loop.reconnects == 0
    assert recs[0]["status"].startswith("restore: P100 1000 kPa outside [0, 400], written 400")
    assert server.mv_writes(0)[0][1] == 400.0
    assert abs(recs[1]["mv"][0] - 400.0) <= config.max_step[0] + 1e-9  # bumpless from the bound
    restore = [r for r in recs[1:] if r["status"].startswith("restore")]
    assert restore and "F200 -50 kg/min outside [0, 400], written 0" in restore[0]["status"]
    held = [r for r in recs if "MV P100 not a finite number (nan)" in r["status"]]
    assert held and all(r["mv"] is None and r["mv_read"][0] == "nan" for r in held)
    assert len(server.writes) and sum(k == "status" for _, k, _ in server.writes) == 30  # status every sample
    back = next(r for r in recs if r["k"] > held[-1]["k"])
    assert back["mv_read"][0] == 250.0 and abs(back["mv"][0] - 250.0) <= config.max_step[0] + 1e-9
    values = [v for _, v in server.mv_writes(0) + server.mv_writes(1)]
    assert all(np.isfinite(v) and 0 <= v <= 400 for v in values)
    frame, _ = read_serve_log(config.log)  # the NaN read comes back as NaN
    assert len(frame) == 30 and frame["MV 0 read"].isna().sum() == len(held)


CONFIG_ERRORS = [  # (tag, node key on the server, what the error says)
    (
        "status",
        "status_double",
        r"tags\.status = 'ns=2;s=Hostile\.status_double' has data type Double; allowed fo"
        r"r the status tag: String",
    ),
    ("heartbeat", "hb_string", r"tags\.heartbeat = .* has data type String"),
    ("mvs[1]", "mv_bool", r"tags\.mvs\[1\] = .* has data type Boolean"),
    ("mvs[1]", "nowhere", r"tags\.mvs\[1\] = 'ns=2;s=Hostile\.nowhere': the server answers BadNodeIdUnknown"),
    ("pv", "nowhere", r"tags\.pv = .*BadNodeIdUnknown \(no such node"),
    ("mvs[0]", "mv_read_only", r"tags\.mvs\[0\] = .* does not let this client write it"),
    ("mode", "mode_string", r"tags\.mode = .* has data type String"),
    (
        "mvs[0]",
        "mv_int16",
        r"tags\.mvs\[0\] = .* has data type Int16 \(-32768 to 32767\), but scaling\.mvs\[0\] maps P100's"
        r" range \[0, 400\] kPa to raw \[0, 400000\]",
    ),
]


def test_configuration_errors_name_the_tag_and_stop(tmp_path):
    """A Status tag of type Double, a heartbeat of type String, a Boolean MV, unknown node ids, an MV the
    client may not write, a String mode, an Int16 MV whose scaling needs 400000 counts: each named at connect;
    serve stops after config_error_tries."""
    extra = {"status_double": "Double", "hb_string": "String", "mv_bool": "Boolean", "mv_read_only": "Double"}
    extra["mv_int16"] = "Int16"
    server = HostileServer(extra=extra | {"mode_string": "String"}, read_only={"mv_read_only"})
    fast = {"reconnect_initial_s": 0.02, "reconnect_max_s": 0.05}

    async def main():
        async with server:
            for i, (tag, key, match) in enumerate(CONFIG_ERRORS):
                t = table(server.port, tmp_path / f"cfg{i}.jsonl", loop=fast)
                t["server"]["endpoint"], t["tags"] = server.endpoint, server.tags()
                if key == "mv_int16":  # 1 raw count = 0.001 kPa: 400 kPa is 400000 counts
                    t["scaling"] = {"mvs": [{"gain": 0.001}, {}]}
                if tag.startswith("mvs"):
                    t["tags"]["mvs"][int(tag[4])] = server.node_id(key)
                else:
                    t["tags"][tag] = server.node_id(key)
                config = parse_config(t)
                with pytest.raises(ConfigurationError, match=match):
                    await serve_hostile(server, config, 20)
                events = [r["event"] for r in json_lines(config.log)]
                assert events.count("configuration error") == config.config_error_tries and events[-1] == "stop"
        assert not server.writes  # nothing written anywhere, status and heartbeat included

    asyncio.run(main())


def test_node_deleted_mid_run_stops_naming_it(tmp_path):
    server = HostileServer()
    config = hostile_config(server, tmp_path / "del.jsonl", loop={"reconnect_initial_s": 0.02, "reconnect_max_s": 0.05})

    async def during(loop):
        await wait_for_sample(loop, 5)
        await server.delete("mvs[1]")

    async def main():
        async with server:
            with pytest.raises(ConfigurationError, match=r"tags\.mvs\[1\] = .*BadNodeIdUnknown"):
                await serve_hostile(server, config, 200, during)

    asyncio.run(main())


def test_lost_connection_retried_and_rate_limit_in_wall_time(tmp_path):
    """A controller asking for the impossible (Wild) through a server restart with the MVs moved meanwhile:
    every value the server received is finite and in range, and moved at most rate_per_s per wall second
    (the per-sample limit with the class's ts of 1 s would allow 1 / period_s times more)."""
    server = HostileServer()
    rate, period = np.array([5.0, 10.0]), 0.05
    config = hostile_config(
        server, tmp_path / "wild.jsonl", limits={"rate_per_s": rate.tolist()}, loop={"period_s": period}
    )
    restarted = []

    async def during(loop):
        await wait_for_sample(loop, 15)
        await server.restart(0.3, {"mvs[0]": 150.0, "mvs[1]": 250.0})
        restarted.append(time.monotonic())

    async def main():
        async with server:
            return await serve_hostile(server, config, 40, during, controller=Wild())

    loop = asyncio.run(main())
    assert loop.reconnects >= 1 and loop.samples == 40
    for i in range(2):
        writes = server.mv_writes(i)
        assert writes and all(np.isfinite(v) and config.low[i] <= v <= config.high[i] for _, v in writes)
        for part in ([w for w in writes if w[0] < restarted[0]], [w for w in writes if w[0] > restarted[0]]):
            for (t0, v0), (t1, v1) in zip(part, part[1:]):
                assert abs(v1 - v0) <= rate[i] * period * (1 + 1e-6)
            (t0, v0), (t1, v1) = part[0], part[-1]
            assert abs(v1 - v0) <= rate[i] * (t1 - t0 + period)  # wall-clock seconds, one period of slack
    after = server.mv_writes(0)[len([w for w in server.mv_writes(0) if w[0] < restarted[0]])]
    assert abs(after[1] - 150.0) <= rate[0] * period + 1e-9  # bumpless from the MV as found after the restart


def test_cli_configuration_error_exits_2_naming_the_tag(tmp_path, capsys):
    from ctxctrl.apps.cli import main

    server = HostileServer(types={"status": "Double"})
    t = table(server.port, tmp_path / "cli.jsonl", loop={"reconnect_initial_s": 0.02, "reconnect_max_s": 0.05})
    t["server"]["endpoint"], t["tags"] = server.endpoint, server.tags()
    cfg = tmp_path / "loop.toml"
    lines = []
    for section, values in t.items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in values.items()]
    cfg.write_text("\n".join(lines) + "\n")
    with server.in_thread():
        rc = main(["serve", "--config", str(cfg)])
    err = capsys.readouterr().err
    assert rc == 2 and "tags.status = 'ns=2;s=Hostile.status' has data type Double; allowed" in err, err


BAD_SCALING = [
    ({"mvs": [{"gain": 1e-320}, {}]}, r"scaling\.mvs\[0\].*not finite"),
    ({"mvs": [{}, {"gain": 1e-310}]}, r"scaling\.mvs\[1\].*not finite"),
    ({"mvs": [{"offset": 1e300}, {}]}, r"scaling\.mvs\[0\].*cannot resolve"),
    ({"pv": {"gain": 1e-320}}, r"scaling\.pv.*not finite"),
    ({"sp": {"offset": -1e17}}, r"scaling\.sp.*cannot resolve"),
]


@pytest.mark.parametrize("scaling,match", BAD_SCALING)
def test_config_refuses_scaling_without_a_finite_raw_range(scaling, match):
    t = copy.deepcopy(GOOD)
    t["scaling"] = scaling
    with pytest.raises(ValueError, match=f"config key {match}"):
        parse_config(t)


# ------------------------------------------------------------------------------------------ plant-server


@pytest.mark.parametrize(
    "args,match",
    [
        (
            ["--setpoints", "0:nan"],
            r"--setpoints: the X2 set-point at 0 s \[%\] must be a finite number >= 0.0 and "
            r"<= 100.0; got nan",
        ),
        (["--setpoints", "0:1e9"], r"X2 set-point at 0 s .* <= 100.0; got 1000000000.0"),
        (["--setpoints", "inf:22"], r"--setpoints: a set-point's time \[s of plant time\] .* >= 0.0; got inf"),
        (["--setpoints=-5:22"], r"time .* got -5.0"),
        (["--setpoints", "0:22,0:23"], r"two set-points at 0 s"),
        (["--plant", "cstr", "--setpoints", "0:25"], r"Ca set-point at 0 s \[mol/L\] .* <= 1.5; got 25.0"),
    ],
)
def test_plant_server_refuses_bad_setpoints(capsys, args, match):
    from ctxctrl.apps.cli import main

    assert main(["plant-server", *args]) == 2
    assert re.search(match, capsys.readouterr().err)


def test_plant_server_holds_its_steady_state_until_a_first_mv_write():
    port = free_port()
    plant = EVAP.sample_plants(1, 0.05, seed=1)  # a member not at rest under the class's u0

    async def main():
        server = PlantServer(port=port, speed=100, theta=plant.theta, setpoints=[(0, 25.0), (5, 22.0)], plant=EVAP)
        async with server:
            sim = asyncio.create_task(server.run())
            await asyncio.sleep(0.3)  # 30 samples' time
            held = server.k, await server.n_pv.read_value(), await server.n_sp.read_value()
            await server.n_mvs[0].write_value(ua.DataValue(ua.Variant(195.0, ua.VariantType.Double)))
            await asyncio.sleep(0.3)
            server.stop_event.set()
            await sim
            return held, server.k, await server.n_sp.read_value()

    (k0, pv0, sp0), k1, sp1 = asyncio.run(main())
    assert k0 == 0 and pv0 == pytest.approx(EVAP.x0[0]) and sp0 == 25.0  # held: no sample, no SP step
    assert k1 > 5 and sp1 == 22.0
