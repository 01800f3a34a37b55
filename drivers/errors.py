"""The drivers package's exception hierarchy (python-can style).

    DriverError
    ├── DriverConfigError          a driver's settings are wrong (name, port, unit id, ...)
    ├── DriverStateError           called in the wrong lifecycle state (not opened, not homed, ...)
    ├── CommsError                 the link failed: connection lost, garbled or missing reply
    │   └── DriverTimeout(CommsError, TimeoutError)   no reply in time
    ├── ProtocolError              the peer answered, but with an error (Modbus exception code,
    │                              SCPI error queue entry, UDS negative response code)
    └── HardwareFault              the device reports a fault: limit hit, following error, stall,
                                   OVP/OCP trip, sensor reset

Every vendor/library exception is wrapped and re-raised ``from`` the original.
"""
from __future__ import annotations


class DriverError(Exception):
    """Base of every error a driver raises. ``device`` names the configured device."""

    def __init__(self, message: str, *, device: str | None = None):
        self.device = device
        super().__init__(f"{device}: {message}" if device else message)


class DriverConfigError(DriverError):
    pass


class DriverStateError(DriverError):
    pass


class CommsError(DriverError):
    pass


class DriverTimeout(CommsError, TimeoutError):
    pass


class ProtocolError(DriverError):
    """The peer answered with an error. ``code`` is the protocol's own code (e.g. Modbus 0x02, NRC 0x33)."""

    def __init__(self, message: str, *, code: int | None = None, device: str | None = None):
        self.code = code
        super().__init__(message, device=device)


class HardwareFault(DriverError):
    """The device reports a fault. ``fault`` is a short machine-readable name (``"limit_x"``, ``"ovp"``)."""

    def __init__(self, message: str, *, fault: str | None = None, device: str | None = None):
        self.fault = fault
        super().__init__(message, device=device)
