"""The station's hardware bundle, built from the config through ``drivers.registry`` only.

On a simulated station the simulator host is started first (``drivers.sim.launcher``) and each
device with a ``sim_device`` gets its address from that device's endpoint.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from drivers import registry
from drivers.errors import DriverError
from host.errors import ConfigError, SafetyError

ROLE_OF = {"table": "table", "heaters": "heater", "sensor": "sensor"}


def _endpoint_settings(model, settings: dict, ep: dict) -> dict:
    """Put a simulator endpoint into a driver's settings: ``host``/``port`` where the driver takes
    a TCP address; a ``socket://host:port`` URL where it takes a serial port or CAN channel."""
    out = dict(settings)
    fields = getattr(model, "model_fields", {})
    url = ep.get("url") or f"socket://{ep['host']}:{ep['port']}"
    if "host" in fields:
        out["host"] = ep["host"]
        if "port" in fields:
            out["port"] = ep["port"]
    elif "port" in fields:             # serial-style: a pyserial URL
        out["port"] = url
    elif "channel" in fields:          # python-can channel (slcan over socket://)
        out["channel"] = url
    elif "url" in fields:
        out["url"] = url
    return out


def make_driver(role: str, dev, endpoints: dict | None = None):
    """Construct (not open) the driver of one ``DeviceSection``."""
    cls = registry.driver_class(role, dev.driver)
    model = getattr(cls, "Settings", None)
    settings = dict(dev.settings)
    if dev.sim_device is not None and endpoints is not None:
        if dev.sim_device not in endpoints:
            raise ConfigError(f"the simulator has no device {dev.sim_device!r} "
                              f"(running: {sorted(endpoints)})", field=f"{dev.name}.sim_device")
        settings = _endpoint_settings(model, settings, endpoints[dev.sim_device])
    if model is not None:
        settings = model.model_validate(settings)
    return cls(settings)


@dataclass
class Hardware:
    """Opened drivers of one station: the table, the heater supplies by name, the sensor."""

    table: object
    supplies: dict
    sensor: object
    extra: dict = field(default_factory=dict)

    def drivers(self):
        return [self.table, *self.supplies.values(), self.sensor]

    def open(self) -> "Hardware":
        for d in self.drivers():
            d.open()
        return self

    def close(self) -> None:
        for d in self.drivers():
            try:
                d.close()
            except Exception:  # noqa: BLE001 - close every driver
                pass


def build_hardware(cfg, endpoints: dict | None = None) -> Hardware:
    hw = cfg.hardware
    return Hardware(table=make_driver("table", hw.table, endpoints),
                    supplies={h.name: make_driver("heater", h, endpoints) for h in hw.heaters},
                    sensor=make_driver("sensor", hw.sensor, endpoints))


def backup_factory(cfg, endpoints: dict | None = None):
    """A callable opening second connections to the table and supplies, for the watchdog."""
    def open_backup():
        table = make_driver("table", cfg.hardware.table, endpoints).open()
        sup = {h.name: make_driver("heater", h, endpoints).open() for h in cfg.hardware.heaters}
        return table, sup
    return open_backup


def open_hardware(cfg, endpoints: dict | None = None) -> Hardware:
    """Build and open every driver; a failure closes what was opened and raises SafetyError."""
    hwb = build_hardware(cfg, endpoints)
    opened = []
    try:
        for d in hwb.drivers():
            d.open()
            opened.append(d)
    except DriverError as exc:
        for d in opened:
            try:
                d.close()
            except Exception:  # noqa: BLE001
                pass
        raise SafetyError(f"cannot connect to the station hardware: {exc}") from exc
    return hwb
