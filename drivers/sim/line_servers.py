"""Line-oriented servers of the simulator host, on TCP sockets that drivers open as pyserial
``socket://HOST:PORT`` URLs (the byte stream a serial port or a serial-to-TCP bridge carries):

* ``table_ascii``: the rotary table's ASCII command set (station_config/maps/table_ascii.md);
* ``supply_scpi``: a three-channel SCPI bench supply (station_config/maps/supply_scpi.md).

Comm faults act on reply lines: drop, delay, garbage, short (a cut line), lost_comms (the
connection is closed and new ones are closed at once); 'exception' makes the device refuse the
command (ASCII: ``ERR <code> injected fault``; SCPI: error ``-200`` queued, command not executed).
"""
from __future__ import annotations

import asyncio
import re

from pydantic import BaseModel, ConfigDict

from drivers.modbus_util import TableMap


class LineOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    #: reply terminator the device sends
    eol: str = "\r\n"


class _LineServer:
    def __init__(self, world, name: str, options: LineOptions):
        self.world = world
        self.name = name
        self.opt = options
        self._server = None
        self._writers: set = set()

    async def start(self) -> dict:
        self._server = await asyncio.start_server(self._serve, self.world.cfg.host, 0)
        port = self._server.sockets[0].getsockname()[1]
        return {"host": self.world.cfg.host, "port": port, "url": f"socket://{self.world.cfg.host}:{port}"}

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            for w in list(self._writers):
                w.close()
            await self._server.wait_closed()
            self._server = None

    def _lost(self) -> bool:
        f = self.world.comm_fault(self.name, consume=False)
        if f is not None and f.kind == "lost_comms":
            self.world.comm_fault(self.name)
            return True
        return False

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._writers.add(writer)
        try:
            while True:
                if self._lost():
                    break
                raw = await reader.readline()
                if not raw:
                    break
                line = raw.decode("ascii", "replace").strip()
                if not line:
                    continue
                if self._lost():
                    break
                fault = self.world.comm_fault(self.name, consume=False)
                if fault is not None and fault.kind == "exception":
                    self.world.comm_fault(self.name)
                    reply = self.refuse(line, fault.code)
                else:
                    reply = self.handle(line)
                if reply is None:
                    continue
                fault = self.world.comm_fault(self.name, consume=False)
                if fault is not None and fault.kind in {"drop", "delay", "garbage", "short"}:
                    self.world.comm_fault(self.name)
                    if fault.kind == "drop":
                        continue
                    if fault.kind == "delay":
                        await asyncio.sleep(fault.delay_s)
                    elif fault.kind == "garbage":
                        writer.write(bytes([0xFF, 0x13, 0x8C, 0x00, 0x7E]) + b"#?\x1b" + self.opt.eol.encode())
                        await writer.drain()
                        continue
                    elif fault.kind == "short":
                        writer.write(reply[: max(len(reply) // 2, 1)].encode())
                        await writer.drain()
                        continue
                writer.write((reply + self.opt.eol).encode("ascii"))
                await writer.drain()
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        finally:
            self._writers.discard(writer)
            writer.close()

    def handle(self, line: str) -> str | None:
        raise NotImplementedError

    def refuse(self, line: str, code: int) -> str | None:
        raise NotImplementedError


class TableAsciiServer(_LineServer):
    """Every command gets exactly one reply line. Angles are integer counts of 1e-4 deg."""

    SCALE_DEG = 1e-4

    def _counts(self, deg: float) -> int:
        return int(round(deg / self.SCALE_DEG))

    def refuse(self, line, code):
        return f"ERR {code} injected fault"

    def handle(self, line: str) -> str | None:
        parts = line.split()
        cmd, args = parts[0].upper(), parts[1:]
        w = self.world
        if cmd == "*IDN?":
            return "IRHS-SIM,RT2-ASCII,0001,1.0"
        if cmd == "POS?":
            st = w.table_status()
            return f"POS {self._counts(st['x']['encoder_deg'])} {self._counts(st['z']['encoder_deg'])}"
        if cmd == "STAT?":
            st = w.table_status()
            flags = 0
            for ax, bits in ((st["x"], (TableMap.STATUS_HOMED_X, TableMap.STATUS_MOVING_X, TableMap.STATUS_INPOS_X, TableMap.STATUS_FAULT_X)),
                             (st["z"], (TableMap.STATUS_HOMED_Z, TableMap.STATUS_MOVING_Z, TableMap.STATUS_INPOS_Z, TableMap.STATUS_FAULT_Z))):
                for flag, on in zip(bits, (ax["homed"], ax["moving"], ax["in_position"], bool(ax["faults"]))):
                    flags |= flag if on else 0
            return f"STAT {flags:04X} {st['x']['faults']:02X} {st['z']['faults']:02X}"
        if cmd == "MOVE":
            if len(args) != 2 or not all(re.fullmatch(r"[+-]?\d+", a) for a in args):
                return "ERR 2 bad argument: MOVE <x_counts> <z_counts>"
            why = w.table_move(int(args[0]) * self.SCALE_DEG, int(args[1]) * self.SCALE_DEG)
            return "OK" if why is None else f"ERR 3 {why}"
        if cmd == "HOME":
            why = w.table_home()
            return "OK" if why is None else f"ERR 3 {why}"
        if cmd == "STOP":
            w.table_stop()
            return "OK"
        if cmd == "RESET":
            w.table_reset_faults()
            return "OK"
        return f"ERR 1 unknown command {cmd!r}"


_SCPI_LONG = {"INSTRUMENT": "INST", "NSELECT": "NSEL", "APPLY": "APPL", "VOLTAGE": "VOLT",
              "CURRENT": "CURR", "PROTECTION": "PROT", "OUTPUT": "OUTP", "MEASURE": "MEAS",
              "SYSTEM": "SYST", "ERROR": "ERR", "TRIPPED": "TRIP", "TRIP": "TRIP", "CLEAR": "CLE",
              "STATE": "STAT", "LEVEL": "LEV"}


class SupplyScpiServer(_LineServer):
    """Three channels (1-based) on the world's heater bank; queries answer one line."""

    def __init__(self, world, name, options):
        super().__init__(world, name, options)
        self.selected = 1
        self.errors: list[tuple[int, str]] = []

    def _err(self, code: int, text: str) -> None:
        if len(self.errors) < 16:
            self.errors.append((code, text))

    def refuse(self, line, code):
        self._err(-200, f"Execution error; injected fault code {code}")
        return None

    @staticmethod
    def _header(h: str) -> str:
        h = h.upper().lstrip(":")
        parts = [_SCPI_LONG.get(p.rstrip("?"), p.rstrip("?")) for p in h.split(":")]
        parts = [p for p in parts if p not in ("LEV", "IMM", "IMMEDIATE", "AMPL", "AMPLITUDE")]
        return ":".join(parts) + ("?" if h.endswith("?") else "")

    def handle(self, line: str) -> str | None:
        replies = [r for r in (self._one(part.strip()) for part in line.split(";") if part.strip())
                   if r is not None]
        return ";".join(replies) if replies else None

    def _channel_arg(self, arg: str | None) -> int | None:
        if not arg:
            return self.selected
        m = re.fullmatch(r"(?:CH)?([123])", arg.strip().upper())
        return int(m.group(1)) if m else None

    def _number(self, arg: str, limit: float) -> float | None:
        try:
            val = float(arg)
        except (TypeError, ValueError):
            self._err(-104, "Data type error")
            return None
        if not 0 <= val <= limit:
            self._err(-222, "Data out of range")
            return None
        return val

    def _one(self, cmd: str) -> str | None:
        head, _, arg = cmd.partition(" ")
        h = self._header(head)
        arg = arg.strip()
        w = self.world
        vmax, imax = w.cfg.heaters.voltage_max_v, w.cfg.heaters.current_max_a
        if h == "*IDN?":
            return "IRHS-SIM,PSU3-SCPI,0001,1.0"
        if h == "*RST":
            for ch in (1, 2, 3):
                w.supply_set(ch, output_on=False, voltage_set_v=0.0, current_set_a=0.0)
                w.supply_clear_trip(ch)
            return None
        if h == "*CLS":
            self.errors.clear()
            return None
        if h == "SYST:ERR?":
            code, text = self.errors.pop(0) if self.errors else (0, "No error")
            return f'{code},"{text}"'
        if h == "INST:NSEL" or h == "INST":
            ch = self._channel_arg(arg)
            if ch is None or not arg:
                self._err(-222, "Data out of range")
            else:
                self.selected = ch
            return None
        if h in ("INST:NSEL?", "INST?"):
            return str(self.selected)
        if h == "APPL":
            fields = [f.strip() for f in arg.split(",")]
            if len(fields) != 3 or (ch := self._channel_arg(fields[0])) is None:
                self._err(-109, "Missing parameter")
                return None
            v, i = self._number(fields[1], vmax), self._number(fields[2], imax)
            if v is not None and i is not None:
                w.supply_set(ch, voltage_set_v=v, current_set_a=i)
            return None
        if h == "APPL?":
            ch = self._channel_arg(arg)
            if ch is None:
                self._err(-222, "Data out of range")
                return None
            c = w.heaters.channels[ch]
            return f"{c.voltage_set_v:.3f},{c.current_set_a:.3f}"
        setters = {"VOLT": ("voltage_set_v", vmax), "CURR": ("current_set_a", imax),
                   "VOLT:PROT": ("ovp_v", vmax * 1.1), "CURR:PROT": ("ocp_a", imax * 1.1)}
        if h in setters:
            field, limit = setters[h]
            if (val := self._number(arg, limit)) is not None:
                w.supply_set(self.selected, **{field: val})
            return None
        if h.endswith("?") and h[:-1] in setters:
            field, _ = setters[h[:-1]]
            return f"{getattr(w.heaters.channels[self.selected], field):.3f}"
        if h in ("VOLT:PROT:TRIP?", "CURR:PROT:TRIP?"):
            kind = "ovp" if h.startswith("VOLT") else "ocp"
            return "1" if w.heaters.channels[self.selected].trip == kind else "0"
        if h in ("VOLT:PROT:CLE", "CURR:PROT:CLE", "OUTP:PROT:CLE"):
            w.supply_clear_trip(self.selected)
            return None
        if h in ("OUTP", "OUTP:STAT"):
            fields = [f.strip().upper() for f in arg.split(",")]
            ch = self.selected if len(fields) == 1 else self._channel_arg(fields[0])
            state = fields[-1]
            if ch is None or state not in ("ON", "OFF", "1", "0"):
                self._err(-224, "Illegal parameter value")
                return None
            w.supply_set(ch, output_on=state in ("ON", "1"))
            return None
        if h in ("OUTP?", "OUTP:STAT?"):
            ch = self._channel_arg(arg)
            if ch is None:
                self._err(-222, "Data out of range")
                return None
            return "1" if w.heater_on(ch) else "0"
        if h in ("MEAS:VOLT?", "MEAS:CURR?", "MEAS:POW?", "MEAS:POWE?"):
            ch = self._channel_arg(arg)
            if ch is None:
                self._err(-222, "Data out of range")
                return None
            v, i = w.supply_measure(ch)
            return f"{v:.3f}" if "VOLT" in h else f"{i:.4f}" if "CURR" in h else f"{v * i:.3f}"
        self._err(-113, "Undefined header")
        return None


def create_table_ascii(world, dev):
    return TableAsciiServer(world, dev.name, LineOptions.model_validate(dev.options()))


def create_supply_scpi(world, dev):
    return SupplyScpiServer(world, dev.name, LineOptions.model_validate(dev.options()))
