"""A hostile OPC UA server for the serve tests: asyncua ``Server()`` on 127.0.0.1 and a free port.

It holds the tags a ``loop.toml`` names (``pv``, ``sp``, ``mvs[i]``, ``mode``, ``status``, ``heartbeat``) and
lets a test put anything in them, as a broken PLC or a careless operator would: NaN, ±inf, 1e300, negative
values, strings and booleans in Double nodes, bad-quality status codes, frozen (stale) timestamps, nodes of
the wrong data type or missing altogether, nodes deleted mid-run, MVs outside their range, and the server
stopped and restarted mid-run. It records every value a client writes, with the server's monotonic time, so
a test checks what reached the "plant", not what serve says it wrote. There is no plant model: the PV is what
the test sets (re-published every ``period`` seconds with a fresh source timestamp unless frozen).
"""

from __future__ import annotations

import asyncio
import socket
import threading
import time
from contextlib import contextmanager
from datetime import datetime, timezone


from asyncua import Server, ua
from asyncua.common.callback import CallbackType

from ctxctrl import plants

NAMESPACE = "urn:ctxctrl:hostile"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class HostileServer:
    """Tags of one plant class's loop, each a node of the data type ``types[key]`` (default: PV, SP and MVs
    Double, mode Boolean, status String, heartbeat Int64), initial values ``values[key]``; ``missing`` keys get
    no node; ``read_only`` keys are not writable by clients; ``extra``: more nodes, ``{key: data type}`` (a
    test points a tag at one of them: many wrong tags on one server).

    ``await start()`` / ``await stop()`` / ``await restart(pause)``, or ``async with``; :meth:`in_thread` runs
    it on its own event loop for a test that drives ``ctxctrl serve`` synchronously (the CLI)."""

    def __init__(
        self,
        plant="evaporator",
        *,
        port: int | None = None,
        types: dict | None = None,
        values: dict | None = None,
        missing=(),
        read_only=(),
        extra: dict | None = None,
        period: float = 0.02,
    ):
        self.plant = plants.get(plant)
        self.port = port or free_port()
        self.endpoint = f"opc.tcp://127.0.0.1:{self.port}/hostile/"
        self.keys = ["pv", "sp", *(f"mvs[{i}]" for i in range(self.plant.n_inputs)), "mode", "status", "heartbeat"]
        self.types = {k: "Double" for k in self.keys} | {"mode": "Boolean", "status": "String", "heartbeat": "Int64"}
        self.types.update(types or {})
        self.types.update(extra or {})
        self.keys += list(extra or {})
        y0 = float(self.plant.x0[self.plant.output_index])
        self.values = {"pv": y0, "sp": y0, "mode": True, "status": "", "heartbeat": 0}
        self.values.update({f"mvs[{i}]": float(u) for i, u in enumerate(self.plant.u0)})
        self.values.update(
            {k: "" if vt == "String" else False if vt == "Boolean" else 0 for k, vt in (extra or {}).items()}
        )
        self.values.update(values or {})
        self.missing, self.read_only = set(missing), set(read_only)
        self.period = period
        self.frozen = False  #: True: the PV is no longer re-published (its timestamp stops: stale)
        self.pv_status = ua.StatusCodes.Good  #: the PV's status code as published
        self.writes = []  #: (server monotonic time, key, value) of every value a client wrote
        self.server = None
        self._task = None

    # ---- the loop.toml side
    def node_id(self, key: str) -> str:
        return f"ns=2;s=Hostile.{key}"

    def tags(self) -> dict:
        """The ``[tags]`` table of a loop on this server."""
        n = self.plant.n_inputs
        out = {k: self.node_id(k) for k in ("pv", "sp", "mode", "status", "heartbeat")}
        out["mvs"] = [self.node_id(f"mvs[{i}]") for i in range(n)]
        return out

    def mv_writes(self, i: int) -> list:
        """``[(time, value), ...]`` of the client's writes to MV ``i``."""
        return [(t, v) for t, k, v in self.writes if k == f"mvs[{i}]"]

    # ---- lifecycle
    async def start(self) -> None:
        server = Server()
        await server.init()
        server.set_endpoint(self.endpoint)
        server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
        ns = await server.register_namespace(NAMESPACE)
        assert ns == 2
        folder = await server.nodes.objects.add_object("ns=2;s=Hostile", "Hostile")
        self.nodes = {}
        for key in self.keys:
            if key in self.missing:
                continue
            vt = ua.VariantType[self.types[key]]
            node = await folder.add_variable(self.node_id(key), key, self._as(self.values[key], vt), varianttype=vt)
            if key not in self.read_only:
                await node.set_writable()
            self.nodes[key] = node
        by_id = {node.nodeid: key for key, node in self.nodes.items()}

        def on_write(event, _dispatcher):
            now = time.monotonic()
            for w in event.request_params.NodesToWrite:
                if w.NodeId in by_id:
                    self.writes.append((now, by_id[w.NodeId], w.Value.Value.Value))

        server.subscribe_server_callback(CallbackType.PostWrite, on_write)
        self.server = server
        await server.start()
        await self.publish()
        self._task = asyncio.create_task(self._publisher())

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None
        if self.server is not None:
            await self.server.stop()
            self.server = None

    async def restart(self, pause: float = 0.2, values: dict | None = None) -> None:
        """Stop the server's network side (every client loses its connection), wait ``pause`` s, put ``values``
        into their tags (as an operator meanwhile) and start again: the same address space, as a PLC whose OPC
        UA stack restarts (and a fraction of a second instead of a new server's seconds)."""
        self._task.cancel()
        await self.server.stop()
        await asyncio.sleep(pause)
        for key, value in (values or {}).items():
            await self.set(key, value)
        await self.server.start()
        self._task = asyncio.create_task(self._publisher())

    async def __aenter__(self):
        await self.start()
        return self

    async def __aexit__(self, *exc):
        await self.stop()

    @contextmanager
    def in_thread(self):
        """Run the server on its own event loop in a thread for the ``with`` block."""
        loop = asyncio.new_event_loop()
        thread = threading.Thread(target=loop.run_forever, daemon=True)
        thread.start()
        asyncio.run_coroutine_threadsafe(self.start(), loop).result(30)
        try:
            yield self
        finally:
            asyncio.run_coroutine_threadsafe(self.stop(), loop).result(30)
            loop.call_soon_threadsafe(loop.stop)
            thread.join(10)
            loop.close()

    # ---- hostility
    @staticmethod
    def _as(value, vt):
        """``value`` as a node of ``vt`` starts with it (the type's zero where it does not convert)."""
        kind = bool if vt == ua.VariantType.Boolean else str if vt == ua.VariantType.String else None
        kind = kind or (float if vt.name in ("Double", "Float") else int)
        try:
            return kind(value)
        except (TypeError, ValueError):
            return kind()

    async def set(self, key: str, value, vt: str | None = None, status=ua.StatusCodes.Good) -> None:
        """Put ``value`` into ``key`` as a Variant of ``vt`` (default: the Python value's own type, so a string
        lands in a Double node), with ``status`` and a fresh timestamp, bypassing the server's type checks."""
        if key == "pv":
            self.values["pv"], self.pv_status = value, status
            return await self.publish()
        self.values[key] = value
        await self._write(key, value, vt, status)

    async def publish(self) -> None:
        """The PV once more with a fresh source timestamp (the publisher does this every ``period``)."""
        if "pv" in self.nodes:
            await self._write("pv", self.values["pv"], None, self.pv_status)

    async def _write(self, key, value, vt, status) -> None:
        if vt is None:
            vt = {bool: "Boolean", str: "String", int: "Int64"}.get(type(value), self.types.get(key, "Double"))
        now = datetime.now(timezone.utc)
        dv = ua.DataValue(
            ua.Variant(value, ua.VariantType[vt]),
            StatusCode=ua.StatusCode(status),
            SourceTimestamp=now,
            ServerTimestamp=now,
        )
        # straight into the address space: asyncua's own write refuses a Variant of another type (and empties a
        # bad-quality value), which is exactly what a hostile server does not do
        attribute = self.server.iserver.aspace._nodes[self.nodes[key].nodeid].attributes[ua.AttributeIds.Value]
        attribute.value, attribute.value_callback = dv, None

    async def delete(self, key: str) -> None:
        """Delete ``key``'s node (a PLC program downloaded without it)."""
        await self.server.delete_nodes([self.nodes.pop(key)])

    async def _publisher(self) -> None:
        while True:
            await asyncio.sleep(self.period)
            if not self.frozen:
                await self.publish()
