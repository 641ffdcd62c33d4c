"""``ctxctrl serve --config loop.toml``: the command line (``configure_parser``, ``run``; wired by
:mod:`ctxctrl.apps.cli`). Every key of the config is checked before anything connects; SIGTERM / SIGINT
stop the loop after the sample under way.
"""

from __future__ import annotations

import asyncio
import signal

from .config import load_config
from .loop import serve

__all__ = ["configure_parser", "run"]


def configure_parser(p) -> None:
    p.add_argument(
        "--config",
        required=True,
        help="the loop's TOML file (endpoint, tags, limits, controller, "
        "security; see the README's 'Running against a plant')",
    )


def run(args) -> int:
    config = load_config(args.config)  # every key checked before anything connects

    async def main():
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)  # finish no write, leave the MVs as they are
        done = await serve(config, stop=stop)
        print(
            f"ctxctrl serve: {done.samples} samples, {done.overruns} overruns, {done.reconnects} reconnects; "
            f"log {config.log}"
        )

    asyncio.run(main())
    return 0
