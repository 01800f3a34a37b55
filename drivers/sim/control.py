"""The simulator host's control channel: JSON lines over a loopback TCP socket.

Request ``{"op": NAME, ...}`` -> reply ``{"ok": true, "result": ...}`` or ``{"ok": false, "error": TEXT}``.

    ping                                   -> "pong"
    state                                  -> world.state() (axes, heaters, virtual time, faults)
    now                                    -> virtual now_s (cheap)
    set_fault   {"fault": FaultSpec}       -> null
    clear_faults                           -> null
    advance     {"dt_s": s}                -> virtual now_s
    sleep       {"dt_s": s}                -> virtual now_s (instant at time_scale 0, else waits)
    settle_heaters {"tol_c": c, "max_s": s} -> {"advanced_s", "stable"}
    reset                                  -> null; the world back to power-on (clock 0)
    endpoints                              -> the device endpoints
    device      {"device": NAME, "request": {"op": ...}} -> that device's own control op
                (e.g. the sensor's ``truth``, ``power_cycle``; see the device's module)
    shutdown                               -> null, then the host exits

A device takes part by optional methods: ``control(request)`` (its own ops, sync or async),
``set_fault(FaultSpec)`` / ``clear_faults()`` (the device fault kinds of
:mod:`drivers.sim.config`, routed by :meth:`drivers.sim.world.World.attach_device`).
"""
from __future__ import annotations

import asyncio
import inspect
import json
import socket

from pydantic import ValidationError


async def serve_json_lines(reader, writer, dispatch, *, after=None) -> None:
    """Serve one JSON-lines connection: each request line -> ``await dispatch(req)`` (or a plain
    return value) -> ``{"ok": true, "result": ...}``; a ValidationError, ValueError, KeyError or
    TypeError -> ``{"ok": false, "error": ...}``. ``after(req, reply)`` runs once the reply is sent.
    Any control channel of a simulated device can use it (:class:`JsonLinesServer`)."""
    try:
        while raw := await reader.readline():
            req = {}
            try:
                req = json.loads(raw)
                if not isinstance(req, dict):
                    raise TypeError("a request is a JSON object {\"op\": ...}")
                result = dispatch(req)
                if inspect.isawaitable(result):
                    result = await result
                reply = {"ok": True, "result": result}
            except ValidationError as exc:
                reply = {"ok": False, "error": f"bad fault: {exc.errors()[0]['msg']}"}
            except (ValueError, KeyError, TypeError) as exc:
                reply = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
            writer.write((json.dumps(reply) + "\n").encode())
            await writer.drain()
            if after is not None:
                after(req, reply)
    except ConnectionError:
        pass
    finally:
        writer.close()


class JsonLinesServer:
    """A JSON-lines control port on ``host``, ephemeral port: every connection is served by
    :func:`serve_json_lines` with ``dispatch`` (and ``after``). ``start() -> {"host", "port"}``."""

    def __init__(self, host: str, dispatch, *, after=None):
        self.host, self.dispatch, self.after = host, dispatch, after
        self._server = None

    async def start(self) -> dict:
        self._server = await asyncio.start_server(self._serve, self.host, 0)
        return {"host": self.host, "port": self._server.sockets[0].getsockname()[1]}

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            self._server = None

    async def _serve(self, reader, writer):
        await serve_json_lines(reader, writer, self.dispatch, after=self.after)


class ControlServer(JsonLinesServer):
    """The simulator host's control channel (ops in the module docstring). ``devices``: name ->
    device server, for the ``device`` op."""

    def __init__(self, world, endpoints: dict, on_shutdown, devices: dict | None = None):
        super().__init__(world.cfg.host, self._dispatch, after=self._after)
        self.world = world
        self.endpoints = endpoints
        self.on_shutdown = on_shutdown
        self.devices = dict(devices or {})

    def _after(self, req: dict, reply: dict) -> None:
        if reply.get("ok") and req.get("op") == "shutdown":
            self.on_shutdown()

    async def _dispatch(self, req: dict):
        op = req.get("op")
        w = self.world
        if op == "ping":
            return "pong"
        if op == "state":
            return w.state()
        if op == "now":
            return w.clock.now_s()
        if op == "set_fault":
            w.set_fault(req["fault"])
            return None
        if op == "clear_faults":
            w.clear_faults()
            return None
        if op == "advance":
            return w.advance(float(req["dt_s"]))
        if op == "sleep":
            await w.clock.async_sleep(float(req["dt_s"]))
            return w.clock.now_s()
        if op == "settle_heaters":
            return w.settle_heaters(float(req.get("tol_c", 0.5)), float(req.get("max_s", 3600.0)))
        if op == "reset":
            w.reset()
            return None
        if op == "endpoints":
            return self.endpoints
        if op == "device":
            return await self._device_op(req)
        if op == "shutdown":
            return None
        raise ValueError(f"unknown op {op!r}")

    async def _device_op(self, req: dict):
        name, request = req.get("device"), req.get("request")
        dev = self.devices.get(name)
        if dev is None:
            raise ValueError(f"no simulated device {name!r} (have: {', '.join(self.devices) or 'none'})")
        control = getattr(dev, "control", None)
        if control is None:
            raise ValueError(f"device {name!r} has no control ops")
        if not isinstance(request, dict):
            raise TypeError('op "device" needs "request": {"op": ...}')
        result = control(request)
        return await result if inspect.isawaitable(result) else result


class ControlError(RuntimeError):
    """The simulator host refused a control request, or cannot be reached."""


class ControlClient:
    """Blocking client of the control channel (for tests, the station and ``irhs sim status``).
    Thread-safe: one request/reply at a time on its connection."""

    def __init__(self, host: str, port: int, timeout_s: float = 10.0):
        import threading

        self.host, self.port, self.timeout_s = host, port, timeout_s
        self._sock = None
        self._file = None
        self._lock = threading.RLock()

    def _connect(self):
        if self._sock is None:
            try:
                self._sock = socket.create_connection((self.host, self.port), timeout=self.timeout_s)
            except OSError as exc:
                raise ControlError(f"cannot reach the simulator control channel at "
                                   f"{self.host}:{self.port}: {exc}") from exc
            self._file = self._sock.makefile("rwb")

    def call(self, op: str, **kwargs):
        with self._lock:
            self._connect()
            try:
                self._file.write((json.dumps({"op": op, **kwargs}) + "\n").encode())
                self._file.flush()
                raw = self._file.readline()
            except OSError as exc:
                self.close()
                raise ControlError(f"control channel {self.host}:{self.port}: {exc}") from exc
            if not raw:
                self.close()
                raise ControlError(f"control channel {self.host}:{self.port} closed")
        reply = json.loads(raw)
        if not reply["ok"]:
            raise ControlError(f"simulator refused {op!r}: {reply['error']}")
        return reply["result"]

    def close(self):
        with self._lock:
            if self._sock is not None:
                try:
                    self._file.close()
                    self._sock.close()
                finally:
                    self._sock = self._file = None

    # -- convenience -------------------------------------------------------------------------------
    def ping(self) -> bool:
        return self.call("ping") == "pong"

    def state(self) -> dict:
        return self.call("state")

    def set_fault(self, kind: str | None = None, **fields) -> None:
        """``set_fault("stall", axis="x")`` or ``set_fault(fault={...})``."""
        fault = fields.pop("fault", None) or {"kind": kind, **fields}
        self.call("set_fault", fault=fault)

    def clear_faults(self) -> None:
        self.call("clear_faults")

    def advance(self, dt_s: float) -> float:
        return self.call("advance", dt_s=dt_s)

    def reset(self) -> None:
        self.call("reset")

    def sleep(self, dt_s: float) -> float:
        return self.call("sleep", dt_s=dt_s)

    def settle_heaters(self, tol_c: float = 0.5, max_s: float = 3600.0) -> dict:
        return self.call("settle_heaters", tol_c=tol_c, max_s=max_s)

    def now_s(self) -> float:
        return self.call("now")

    def device(self, name: str, op: str, **kwargs):
        """One control op of simulated device ``name`` through the host's channel, e.g.
        ``device("sensor", "truth")`` or ``device("sensor", "power_cycle")``."""
        return self.call("device", device=name, request={"op": op, **kwargs})

    def table_pose_deg(self) -> tuple[float, float]:
        t = self.state()["table"]
        return t["omega_x_deg"], t["omega_z_deg"]
