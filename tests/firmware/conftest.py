"""Fixtures of the firmware tests: the golden-vector file, the firmware library through
drivers/sim/fwlib.py, and a udsoncan client wired straight to a simulated unit."""
from __future__ import annotations

import collections
import hashlib
import hmac
import struct
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import udsoncan
from udsoncan.client import Client
from udsoncan.connections import BaseConnection
from udsoncan.exceptions import TimeoutException

from drivers.sensor_can import RawDidCodec
from drivers.sim import fwlib

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = ROOT / "firmware" / "tests" / "golden" / "vectors_v1.txt"


@dataclass
class GoldenCase:
    name: str
    serial: str
    fields: list
    meta: list = field(default_factory=list)
    block: bytes = b""
    c2w: list = field(default_factory=list)
    w2c: list = field(default_factory=list)
    bad: list = field(default_factory=list)      # (reason_code, what, bytes)


def load_golden(path: Path = GOLDEN) -> list[GoldenCase]:
    cases: list[GoldenCase] = []
    for line in path.read_text().splitlines():
        if not line or line.startswith("#"):
            continue
        tag, *rest = line.split()
        if tag == "case":
            cases.append(GoldenCase(rest[0], rest[1], rest[2:]))
        elif tag == "meta":
            cases[-1].meta = rest
        elif tag == "block":
            cases[-1].block = bytes.fromhex(rest[0])
        elif tag == "c2w":
            cases[-1].c2w.append([float(x) for x in rest])
        elif tag == "w2c":
            cases[-1].w2c.append([float(x) for x in rest])
        elif tag == "bad":
            cases[-1].bad.append((int(rest[0]), rest[1], bytes.fromhex(rest[2])))
    return cases


@pytest.fixture(scope="session")
def golden() -> list[GoldenCase]:
    return load_golden()


@pytest.fixture(scope="session")
def lib():
    try:
        return fwlib.load_library()
    except fwlib.FirmwareLibraryMissing as exc:
        pytest.fail(str(exc))


class DirectConnection(BaseConnection):
    """udsoncan connection whose other end is a FirmwareUnit (one PDU in, one PDU out)."""

    def __init__(self, unit: fwlib.FirmwareUnit):
        super().__init__("fw")
        self.unit, self.rx, self.opened = unit, collections.deque(), False

    def open(self):
        self.opened = True
        return self

    def close(self):
        self.opened = False

    def is_open(self):
        return self.opened

    def specific_send(self, payload, timeout=None):
        resp = self.unit.handle(payload)
        if resp is not None:
            self.rx.append(resp)

    def specific_wait_frame(self, timeout=None):
        if not self.rx:
            raise TimeoutException("no response")
        return self.rx.popleft()

    def empty_rxqueue(self):
        self.rx.clear()


def demo_key(level, seed, params=None):
    return hmac.new(fwlib.DEMO_KEY, bytes(seed), hashlib.sha256).digest()


STORE_STATUS = struct.Struct("<BBIIBBIIHBB")
SENSOR_STATUS = struct.Struct("<BBBBIIII")


def client_config() -> dict:
    cfg = dict(udsoncan.configs.default_client_config)
    cfg.update({
        "data_identifiers": {0xF18C: udsoncan.AsciiCodec(16), 0xF195: udsoncan.AsciiCodec(16),
                             0xFD00: RawDidCodec(), 0xFD01: RawDidCodec(), 0xFD02: RawDidCodec(),
                             0xFD03: RawDidCodec(), 0xFD04: RawDidCodec()},
        "security_algo": demo_key,
        "exception_on_negative_response": True,
        "use_server_timing": False,
        "request_timeout": 1.0,
    })
    return cfg


@pytest.fixture
def clock():
    """A settable millisecond clock for the unit."""
    class Clock:
        now_ms = 1000

        def __call__(self):
            return self.now_ms
    return Clock()


@pytest.fixture
def unit(lib, clock):
    return fwlib.FirmwareUnit("IRHS-0001", clock_ms=clock)


@pytest.fixture
def client(unit):
    with Client(DirectConnection(unit), config=client_config()) as c:
        yield c
