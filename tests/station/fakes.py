"""In-process fake drivers implementing drivers.interfaces, for ENGINE tests only (the engine's
step logic, safety and journal; the sequences' acceptance tests run against the real simulators).

Each fake can be told to hang (block in the next call until released) or to raise a driver error,
so the engine's watchdog, timeouts and retries can be exercised deterministically."""
from __future__ import annotations

import threading
import time

from drivers.errors import CommsError, DriverStateError, HardwareFault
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


__all__ = ["FakeTable", "FakeSupply", "CommsError", "HardwareFault"]


# --------------------------------------------------------------------------------------------------
class RenderingSensor:
    """An in-process SensorUnderTest double for developing the sequences before the CAN sensor
    simulator exists: renders frames with host.frames from the simulators' TRUE table pose and
    heater temperatures (read over the sim control channel), keeps a staged/active block, and
    reprojects with the active block's model. Not a substitute for the wire-level simulator."""

    name = "rendering_sensor"

    def __init__(self, control, serial="SN-SIM-1", camera=None, extrinsics=None,
                 deterministic=False):
        from host.calibration.models import TABLE2_TRUE_INTRINSICS
        from host.calibration.simulation import TABLE2_TRUE_EXTRINSICS

        self.control = control
        self.serial = serial
        self.camera = camera or TABLE2_TRUE_INTRINSICS
        self.extrinsics = extrinsics or TABLE2_TRUE_EXTRINSICS
        self.staged = None
        self.active = None
        self.n_frames = 0
        self.bytes_read = 0
        self.is_open = False
        self.session = "default"
        self.unlocked = False
        self.deterministic = deterministic   # noise seeded by the pose, not the frame count

    def open(self):
        self.is_open = True
        return self

    def close(self):
        self.is_open = False

    def safe_state(self):
        return []

    def identify(self):
        from drivers.interfaces import SensorIdentity

        return SensorIdentity(self.serial, "IRHSFW-1.0.0")

    def enter_session(self, session):
        self.session = session
        if session == "default":
            self.unlocked = False

    def unlock(self):
        self.unlocked = True

    def capture(self, windows=None):
        from drivers.interfaces import Frame
        from host.frames.render import render_frame

        st = self.control.state()
        ox, oz = st["table"]["omega_x_deg"], st["table"]["omega_z_deg"]
        temps = [st["heaters"][str(k)]["temp_c"] for k in (1, 2, 3)]
        self.n_frames += 1
        seed = (int(round(ox * 100)) * 100003 + int(round(oz * 100))) if self.deterministic \
            else self.n_frames
        f = render_frame(self.camera, self.extrinsics, temps, ox, oz, seed=seed % (1 << 31),
                         windows=windows)
        if windows:
            self.bytes_read += sum(w.width * w.height * 2 for w in windows)
            return Frame(self.n_frames, st["time_s"], None, list(f.windows), f.window_pixels)
        self.bytes_read += f.pixels.size * 2
        return Frame(self.n_frames, st["time_s"], f.pixels)

    def read_active_block(self):
        return self.active or b""

    def write_staged_block(self, block):
        assert self.session == "programming" and self.unlocked
        self.staged = bytes(block)

    def read_staged_block(self):
        return self.staged

    def commit_staged_block(self):
        from drivers.interfaces import ParameterState, StoreStatus
        from host import paramblock

        paramblock.check(paramblock.decode(self.staged), self.serial, 384, 288)
        self.active = self.staged
        return ParameterState(StoreStatus.VALID, "A", 1, paramblock.decode(self.active).crc32)

    def parameter_state(self):
        from drivers.interfaces import ParameterState, StoreStatus

        return ParameterState(StoreStatus.VALID if self.active else StoreStatus.UNCALIBRATED,
                              "A" if self.active else None, 1 if self.active else None, None)

    def _model(self):
        from host import paramblock

        return paramblock.decode(self.active).model

    def cam2world(self, pixels_uv):
        return self._model().unproject(pixels_uv)

    def world2cam(self, rays_xyz):
        return self._model().project(rays_xyz)[0]
