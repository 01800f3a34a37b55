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

    def check(self, name):
        self.calls.append(name)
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
        pass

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
        pass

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
        self.on[channel] = False

    def read(self, channel):
        v, i = self.sets[channel]
        on = self.on[channel]
        return ChannelReading(channel, on, v, i, v if on else 0.0, v / 12.0 if on else 0.0,
                              *self.prot.get(channel, (0.0, 0.0)))



