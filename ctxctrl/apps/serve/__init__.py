"""``ctxctrl serve --config loop.toml``: a controller of ctxctrl against a real OPC UA server (asyncua), safely.

Once a sample the loop reads PV, SP, the mode and the MVs in one read request, steps the controller and writes
the MVs with the status and heartbeat tags in one write request. **Every MV value written passes one guard**
(:class:`ctxctrl.apps.serve.guard.MVGuard`): finite, of its node's type, inside the range and within the rate
limit, checked on the value the node will hold. ``docs/serve.md`` has the whole contract; the safety rules, in
the order the loop checks them every sample, are in :mod:`ctxctrl.apps.serve.loop`.

One module per job, each importing only the ones listed before it:

- :mod:`~ctxctrl.apps.serve.guard`: the MV guard (``MVGuard``, ``Approved``, ``GuardRefused``) and the raw /
  engineering ``Scale`` of a tag; no I/O, nothing else of ctxctrl;
- :mod:`~ctxctrl.apps.serve.config`: ``loop.toml`` checked into a ``LoopConfig`` before anything connects;
- :mod:`~ctxctrl.apps.serve.controller`: the configured controller, the contextual one compiled in the background;
- :mod:`~ctxctrl.apps.serve.lock`: ``LoopLock``, one ``serve`` per loop;
- :mod:`~ctxctrl.apps.serve.requests`: operator requests (manual / auto, a set-point) through a file beside
  the log, which the dashboard's Live page writes;
- :mod:`~ctxctrl.apps.serve.loop`: ``ServeLoop``, the OPC UA client loop, and ``serve`` (the loop under its lock);
- :mod:`~ctxctrl.apps.serve.cli`: ``ctxctrl serve``'s ``configure_parser`` and ``run``.

Import names from their module (``from ctxctrl.apps.serve.guard import MVGuard``): this package re-exports
nothing, so importing one module (the Live page's ``requests``) loads no more than it needs. asyncua is
imported only where a node id is checked or a connection made.
"""
