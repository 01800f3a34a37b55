"""The simulator host process: ``python -m drivers.sim.host`` with a SimConfig as JSON on stdin.

Starts every configured device server and the control channel on 127.0.0.1 (ephemeral ports) on
one asyncio loop sharing one :class:`~drivers.sim.world.World`, then prints ONE JSON line on stdout:
``{"ready": true, "pid": ..., "endpoints": {name: {...}}, "control": {"host", "port"}}`` (or
``{"ready": false, "error": ...}`` and exit code 2). It runs until the control op ``shutdown``,
SIGTERM/SIGINT, or its parent process goes away; then it closes every server.
"""
from __future__ import annotations

import asyncio
import json
import os
import signal
import sys


async def _main(cfg) -> int:
    from drivers.sim.control import ControlServer
    from drivers.sim.devices import create_device
    from drivers.sim.world import World

    world = World(cfg)
    servers, endpoints, devices = [], {}, {}
    stop = asyncio.Event()
    parent = os.getppid()
    try:
        for dev in cfg.devices:
            srv = create_device(world, dev)
            if hasattr(srv, "set_fault"):
                world.attach_device(dev.name, srv)
            endpoints[dev.name] = {"kind": dev.kind, **(await srv.start())}
            servers.append(srv)
            devices[dev.name] = srv
        control = ControlServer(world, endpoints, stop.set, devices)
        ctl_ep = await control.start()
        servers.append(control)
    except Exception as exc:  # noqa: BLE001 - reported to the launcher as one line
        print(json.dumps({"ready": False, "error": f"{type(exc).__name__}: {exc}"}), flush=True)
        for srv in servers:
            await srv.stop()
        return 2
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    print(json.dumps({"ready": True, "pid": os.getpid(), "endpoints": endpoints, "control": ctl_ep}),
          flush=True)
    while not stop.is_set():
        try:
            await asyncio.wait_for(stop.wait(), timeout=1.0)
        except asyncio.TimeoutError:
            if os.getppid() != parent:    # the launcher died: do not linger
                break
    for srv in reversed(servers):
        try:
            await srv.stop()
        except Exception:  # noqa: BLE001 - closing down; nothing left to report to
            pass
    return 0


def main() -> int:
    from pydantic import ValidationError

    from drivers.sim.config import SimConfig

    try:
        cfg = SimConfig.model_validate_json(sys.stdin.read() or "{}")
    except ValidationError as exc:
        print(json.dumps({"ready": False, "error": f"bad SimConfig: {exc}"}), flush=True)
        return 2
    return asyncio.run(_main(cfg))


if __name__ == "__main__":
    sys.exit(main())
