"""pymodbus servers of the simulator host: the rotary table (Modbus TCP, and RTU framing over a
TCP socket) and RD60xx-style supplies, all backed by the shared :class:`~drivers.sim.world.World`.

Each server is a ``pymodbus.server.ModbusTcpServer`` with a ``SimDevice`` whose ``action`` hook
refreshes the registers from the world before a read and applies a write to the world. Comm faults
(world.comm_fault) act in that hook (delay, exception code) and in ``trace_packet`` on the reply
bytes (drop, garbage, short frame, lost comms).
"""
from __future__ import annotations

import asyncio
import functools
import logging
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from drivers.modbus_util import Rd60xxMap, TableMap, int32_to_regs, regs_to_int32

# pymodbus logs every injected fault (exception replies, bad frames) at warning/error level
logging.getLogger("pymodbus").setLevel(logging.CRITICAL)


class TableModbusOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    unit_id: int = Field(1, ge=1, le=247)
    word_order: Literal["big", "little"] = "big"
    #: degrees per count of the angle registers
    angle_scale_deg: float = Field(1e-4, gt=0)


class Rd60xxOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    #: unit id -> supply channel (= heater target) it powers, e.g. {1: 1, 2: 2, 3: 3}
    units: dict[int, int] = {1: 1, 2: 2, 3: 3}
    #: 'rtu': RTU frames over the TCP socket (an RS485 line behind a serial-to-TCP bridge);
    #: 'socket': Modbus TCP
    framer: Literal["rtu", "socket"] = "rtu"


class _ModbusSimServer:
    """Common part: one pymodbus TCP listener, the comm-fault hooks, start/stop."""

    def __init__(self, world, name: str, framer: str):
        self.world = world
        self.name = name
        self.framer = framer
        self._server = None
        self._reply_fault = None
        self._delay_s = 0.0

    def _devices(self):
        raise NotImplementedError

    def _trace_packet(self, sending: bool, data: bytes) -> bytes:
        if not sending:
            return data
        fault, self._reply_fault = self._reply_fault, None
        if fault is None:
            return data
        if fault.kind in {"drop", "lost_comms"}:
            return b""
        header = 7 if self.framer == "socket" else 1
        if fault.kind == "garbage":
            return data[:header] + bytes(b ^ 0x5A for b in data[header:])
        if fault.kind == "short":
            return data[: max(len(data) // 2, 1)]
        return data

    def _wrap_new_connection(self, make_handler):
        """While 'lost_comms' is active, requests never reach the device: incoming bytes are
        swallowed before framing (nothing executed, nothing answered)."""
        def new_connection():
            handler = make_handler()
            receive = handler.callback_data

            def callback_data(data: bytes, addr=None) -> int:
                fault = self.world.comm_fault(self.name, consume=False)
                if fault is not None and fault.kind == "lost_comms":
                    self.world.comm_fault(self.name)
                    return len(data)
                return receive(data, addr)
            handler.callback_data = callback_data
            return handler
        return new_connection

    async def _comm_fault_hook(self):
        """Called once per request; returns an exception code to answer with, or None. A 'delay'
        is served by ``_late`` after the request has been carried out (the reply is late, the
        device acted on time), so a late reply never acts on the world after its client gave up."""
        from pymodbus.constants import ExcCodes

        self._delay_s = 0.0
        fault = self.world.comm_fault(self.name)
        if fault is None:
            return None
        if fault.kind == "delay":
            self._delay_s = fault.delay_s
            return None
        if fault.kind == "exception":
            try:
                return ExcCodes(fault.code)
            except ValueError:
                return ExcCodes.DEVICE_FAILURE
        self._reply_fault = fault
        return None

    async def _late(self, result):
        if self._delay_s:
            delay, self._delay_s = self._delay_s, 0.0
            await asyncio.sleep(delay)
        return result

    async def start(self) -> dict:
        from pymodbus import FramerType
        from pymodbus.server import ModbusTcpServer

        framer = FramerType.SOCKET if self.framer == "socket" else FramerType.RTU
        self._server = ModbusTcpServer(self._devices(), framer=framer,
                                       address=(self.world.cfg.host, 0),
                                       trace_packet=self._trace_packet)
        self._server.callback_new_connection = self._wrap_new_connection(self._server.callback_new_connection)
        await self._server.serve_forever(background=True)
        port = self._server.transport.sockets[0].getsockname()[1]
        ep = {"host": self.world.cfg.host, "port": port, "framer": self.framer}
        if self.framer == "rtu":
            ep["url"] = f"socket://{self.world.cfg.host}:{port}"
        return ep

    async def stop(self) -> None:
        if self._server is not None:
            await self._server.shutdown()
            self._server = None


class TableModbusServer(_ModbusSimServer):
    """The table controller (map: drivers.modbus_util.TableMap, station_config/maps/table_modbus.md)."""

    def __init__(self, world, name: str, options: TableModbusOptions, framer: str):
        super().__init__(world, name, framer)
        self.opt = options

    def _devices(self):
        from pymodbus.simulator import DataType, SimData, SimDevice

        regs = [0] * TableMap.REGISTER_COUNT
        regs[TableMap.MODEL_ADDR0] = TableMap.MODEL_ID
        return SimDevice(self.opt.unit_id, simdata=[SimData(0, values=regs, datatype=DataType.REGISTERS)],
                         action=self._action)

    def _counts(self, deg: float) -> int:
        return int(round(deg / self.opt.angle_scale_deg))

    def _refresh(self, regs: list[int]) -> None:
        st = self.world.table_status()
        x, z = st["x"], st["z"]
        flags = 0
        for ax, homed, moving, inpos, fault in (
                (x, TableMap.STATUS_HOMED_X, TableMap.STATUS_MOVING_X, TableMap.STATUS_INPOS_X, TableMap.STATUS_FAULT_X),
                (z, TableMap.STATUS_HOMED_Z, TableMap.STATUS_MOVING_Z, TableMap.STATUS_INPOS_Z, TableMap.STATUS_FAULT_Z)):
            flags |= (homed if ax["homed"] else 0) | (moving if ax["moving"] else 0)
            flags |= (inpos if ax["in_position"] else 0) | (fault if ax["faults"] else 0)
        regs[TableMap.STATUS_ADDR0] = flags
        regs[TableMap.FAULT_X_ADDR0] = x["faults"]
        regs[TableMap.FAULT_Z_ADDR0] = z["faults"]
        wo = self.opt.word_order
        regs[TableMap.POS_X_ADDR0:TableMap.POS_X_ADDR0 + 2] = int32_to_regs(self._counts(x["encoder_deg"]), wo)
        regs[TableMap.POS_Z_ADDR0:TableMap.POS_Z_ADDR0 + 2] = int32_to_regs(self._counts(z["encoder_deg"]), wo)

    async def _action(self, function_code, start_address, address, count, registers, set_values):
        if (exc := await self._comm_fault_hook()) is not None:
            return exc
        return await self._late(self._table_request(start_address, address, registers, set_values))

    def _table_request(self, start_address, address, registers, set_values):
        from pymodbus.constants import ExcCodes

        if set_values is None:
            self._refresh(registers)
            return None
        # a write: merge it into a copy, then act on the command register
        regs = list(registers)
        for i, v in enumerate(set_values):
            regs[address - start_address + i] = int(v)
        lo, hi = address, address + len(set_values)
        read_only = range(TableMap.STATUS_ADDR0, TableMap.POS_Z_ADDR0 + 2)
        if any(a in read_only for a in range(lo, hi)):
            return ExcCodes.ILLEGAL_ADDRESS
        if lo <= TableMap.COMMAND_ADDR0 < hi:
            cmd = regs[TableMap.COMMAND_ADDR0]
            wo, k = self.opt.word_order, self.opt.angle_scale_deg
            if cmd == TableMap.CMD_MOVE:
                tx = regs_to_int32(regs[TableMap.TARGET_X_ADDR0:TableMap.TARGET_X_ADDR0 + 2], wo) * k
                tz = regs_to_int32(regs[TableMap.TARGET_Z_ADDR0:TableMap.TARGET_Z_ADDR0 + 2], wo) * k
                if self.world.table_move(tx, tz) is not None:
                    return ExcCodes.DEVICE_FAILURE
            elif cmd == TableMap.CMD_STOP:
                self.world.table_stop()
            elif cmd == TableMap.CMD_HOME:
                if self.world.table_home() is not None:
                    return ExcCodes.DEVICE_FAILURE
            elif cmd == TableMap.CMD_RESET:
                self.world.table_reset_faults()
            else:
                return ExcCodes.ILLEGAL_VALUE
        return None


class Rd60xxServer(_ModbusSimServer):
    """One RS485 line (or TCP gateway) with RD60xx-style units, each powering one channel."""

    def __init__(self, world, name: str, options: Rd60xxOptions):
        super().__init__(world, name, options.framer)
        self.opt = options

    def _devices(self):
        from pymodbus.simulator import DataType, SimData, SimDevice

        devs = []
        for unit, ch in self.opt.units.items():
            regs = [0] * Rd60xxMap.REGISTER_COUNT
            regs[Rd60xxMap.MODEL_ADDR0] = Rd60xxMap.MODEL_ID
            regs[Rd60xxMap.SERIAL_LO_ADDR0] = 1000 + unit
            regs[Rd60xxMap.FIRMWARE_ADDR0] = 128
            devs.append(SimDevice(unit, simdata=[SimData(0, values=regs, datatype=DataType.REGISTERS)],
                                  action=functools.partial(self._action, ch)))
        return devs

    def _refresh(self, ch: int, regs: list[int]) -> None:
        c = self.world.heaters.channels[ch]
        v, i = self.world.supply_measure(ch)
        m = Rd60xxMap
        regs[m.V_SET_ADDR0] = round(c.voltage_set_v / m.V_SCALE)
        regs[m.I_SET_ADDR0] = round(c.current_set_a / m.I_SCALE)
        regs[m.V_OUT_ADDR0] = round(v / m.V_SCALE)
        regs[m.I_OUT_ADDR0] = round(i / m.I_SCALE)
        regs[m.P_OUT_ADDR0] = min(round(v * i / m.P_SCALE), 0xFFFF)
        regs[m.V_IN_ADDR0] = 3600
        regs[m.PROTECT_ADDR0] = {None: 0, "ovp": 1, "ocp": 2}[c.trip]
        regs[m.CV_CC_ADDR0] = 1 if (c.output_on and c.voltage_set_v / self.world.heaters.plates[ch].cfg.resistance_ohm > c.current_set_a) else 0
        regs[m.OUTPUT_ADDR0] = 1 if (c.output_on and not c.trip) else 0
        regs[m.OVP_ADDR0] = round(c.ovp_v / m.V_SCALE)
        regs[m.OCP_ADDR0] = round(c.ocp_a / m.I_SCALE)

    async def _action(self, ch, function_code, start_address, address, count, registers, set_values):
        if (exc := await self._comm_fault_hook()) is not None:
            return exc
        return await self._late(self._supply_request(ch, address, registers, set_values))

    def _supply_request(self, ch, address, registers, set_values):
        from pymodbus.constants import ExcCodes

        self._refresh(ch, registers)
        if set_values is None:
            return None
        m = Rd60xxMap
        writable = {m.V_SET_ADDR0: ("voltage_set_v", m.V_SCALE), m.I_SET_ADDR0: ("current_set_a", m.I_SCALE),
                    m.OVP_ADDR0: ("ovp_v", m.V_SCALE), m.OCP_ADDR0: ("ocp_a", m.I_SCALE),
                    m.OUTPUT_ADDR0: ("output_on", None), m.PROTECT_ADDR0: ("protect", None)}
        changes = {}
        for k, raw in enumerate(set_values):
            a = address + k
            if a not in writable:
                return ExcCodes.ILLEGAL_ADDRESS
            field, scale = writable[a]
            if field == "protect":
                if raw != 0:
                    return ExcCodes.ILLEGAL_VALUE
                self.world.supply_clear_trip(ch)
            elif field == "output_on":
                if raw not in (0, 1):
                    return ExcCodes.ILLEGAL_VALUE
                changes[field] = bool(raw)
            else:
                value = raw * scale
                limit = self.world.cfg.heaters.voltage_max_v * 1.1 if field.endswith("_v") \
                    else self.world.cfg.heaters.current_max_a * 1.1
                if value > limit:
                    return ExcCodes.ILLEGAL_VALUE
                changes[field] = value
        if changes:
            self.world.supply_set(ch, **changes)
        return None


def create_table_tcp(world, dev):
    return TableModbusServer(world, dev.name, TableModbusOptions.model_validate(dev.options()), "socket")


def create_table_rtu(world, dev):
    return TableModbusServer(world, dev.name, TableModbusOptions.model_validate(dev.options()), "rtu")


def create_rd60xx(world, dev):
    return Rd60xxServer(world, dev.name, Rd60xxOptions.model_validate(dev.options()))
