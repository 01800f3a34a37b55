"""In-process fake drivers implementing drivers.interfaces, for ENGINE tests only (the engine's
step logic, safety and journal; the sequences' acceptance tests run against the real simulators).

Each fake can be told to hang (block in the next call until released) or to raise a driver error,
so the engine's watchdog, timeouts and retries can be exercised deterministically."""
from __future__ import annotations

import threading
import time

from drivers.errors import DriverStateError
from drivers.interfaces import ChannelReading, HeaterSupply, RotaryTable, TableStatus


class _Faults:
    def __init__(self):
        self.hang = threading.Event()      # set: the next call blocks until released
        self.release = threading.Event()
        self.raise_next: list[Exception] = []
        self.calls: list[str] = []
        #: persistent faults of one named call: ``fail_on["output_off"] = CommsError(...)`` makes
        #: every such call raise; a name in ``hang_on`` makes every such call block until released
        self.fail_on: dict[str, Exception] = {}
        self.hang_on: set[str] = set()

    def check(self, name):
        self.calls.append(name)
        if name in self.fail_on:
            raise self.fail_on[name]
        if name in self.hang_on:
            while not self.release.is_set():
                time.sleep(0.01)
            return
        if self.raise_next:
            raise self.raise_next.pop(0)
        if self.hang.is_set():
            self.hang.clear()
            while not self.release.is_set():   # interruptible by signals (time.sleep)
                time.sleep(0.01)


class FakeTable(RotaryTable):
    name = "fake_table"

    def __init__(self, settings=None):
        super().__init__()
        self.f = _Faults()
        self.pos = (0.0, 0.0)
        self.moving = False
        self.homed = False
        self.stops = 0

    def _open(self):
        self.f.check("open")

    def _close(self):
        pass

    def home(self, timeout_s):
        self.f.check("home")
        self.homed, self.pos = True, (0.0, 0.0)

    def move_to(self, omega_x_deg, omega_z_deg):
        self.f.check("move_to")
        if not self.homed:
            raise DriverStateError("not homed", device=self.name)
        self.pos, self.moving = (omega_x_deg, omega_z_deg), True

    def wait_in_position(self, timeout_s):
        self.f.check("wait_in_position")
        self.moving = False
        return self.status()

    def position(self):
        return self.pos

    def status(self):
        return TableStatus(self.pos[0], self.pos[1], self.homed, self.moving, not self.moving)

    def stop(self):
        self.stops += 1
        self.moving = False


class FakeSupply(HeaterSupply):
    name = "fake_supply"

    def __init__(self, settings=None):
        super().__init__()
        self.f = _Faults()
        self.prot = {}
        self.on = {1: False, 2: False, 3: False}
        self.sets = {1: (0, 0), 2: (0, 0), 3: (0, 0)}
        self.off_calls = 0

    def _open(self):
        self.f.check("open")

    def _close(self):
        pass

    @property
    def channels(self):
        return (1, 2, 3)

    def set_protection(self, channel, ovp_v, ocp_a):
        self.f.check("set_protection")
        self.prot[channel] = (ovp_v, ocp_a)

    def set_output(self, channel, voltage_v, current_a):
        self.f.check("set_output")
        self.sets[channel] = (voltage_v, current_a)

    def output_on(self, channel):
        self.f.check("output_on")
        if channel not in self.prot:
            raise DriverStateError("protection not set", device=self.name)
        self.on[channel] = True

    def output_off(self, channel):
        self.off_calls += 1
        self.f.check("output_off")
        self.on[channel] = False

    def read(self, channel):
        v, i = self.sets[channel]
        on = self.on[channel]
        return ChannelReading(channel, on, v, i, v if on else 0.0, v / 12.0 if on else 0.0,
                              *self.prot.get(channel, (0.0, 0.0)))


class FakeSensor:
    """Only what start-up needs of a sensor driver: open / close (with the same fault knobs)."""

    name = "fake_sensor"

    def __init__(self):
        self.f = _Faults()
        self.is_open = False

    def open(self):
        self.f.check("open")
        self.is_open = True
        return self

    def close(self):
        self.is_open = False


class FakeClock:
    """A hardware clock (``now_s``) that can be made to fail (``fail = exc``), like the
    simulators' virtual clock when its control link is down."""

    def __init__(self):
        self.fail: Exception | None = None
        self.t: float | None = None        # set: the clock reads this (a virtual time)

    def now_s(self) -> float:
        if self.fail is not None:
            raise self.fail
        return time.monotonic() if self.t is None else self.t


def fake_backup(table=None, supplies=None, *, fail_open: Exception | None = None):
    """A backup factory over fakes; ``factory.calls`` counts the connections opened, the drivers
    handed out are in ``factory.made``. ``fail_open``: every open raises it."""
    def factory():
        factory.calls += 1
        if fail_open is not None:
            raise fail_open
        t = table if table is not None else FakeTable()
        s = supplies if supplies is not None else {"supply1": FakeSupply()}
        t.open()
        for sup in s.values():
            sup.open()
        factory.made.append((t, s))
        return t, s
    factory.calls = 0
    factory.made = []
    return factory
