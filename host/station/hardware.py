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


def device_settings(dev, model=None, endpoint: dict | None = None,
                    sim_options: dict | None = None) -> dict:
    """The settings one driver is constructed with: the configured ``dev.settings``, its
    ``name`` defaulting to the configured device name (driver errors then name it), and on a
    simulated station the simulated device's address from its ``endpoint`` (``{"kind", "host",
    "port", "url", ...}``): through ``drivers.sim.launcher.driver_settings_for`` (which also fills
    an RD60xx supply's ``units`` list from the simulated device's ``sim_options``) for the kinds it
    knows, else the endpoint's address in the settings' address field (sensors: the CAN channel)."""
    settings = dict(dev.settings)
    fields = getattr(model, "model_fields", {})
    if "name" in fields:
        settings.setdefault("name", dev.name)
    if endpoint is None:
        return settings
    from drivers.sim.launcher import driver_settings_for

    try:
        _role, driver, filled = driver_settings_for(endpoint, sim_options)
    except KeyError:
        return _endpoint_settings(model, settings, endpoint)
    if driver != dev.driver:
        raise ConfigError(f"simulated device {dev.sim_device!r} ({endpoint.get('kind')}) needs "
                          f"driver {driver!r}", field=f"{dev.name}.driver", value=dev.driver)
    return {**settings, **filled}


def sim_device_options(cfg, dev) -> dict | None:
    """The ``simulator.devices[]`` options of ``dev.sim_device`` (None: not simulated)."""
    sim = getattr(cfg, "simulator", None)
    if sim is None or dev.sim_device is None:
        return None
    return next((d.options() for d in sim.devices if d.name == dev.sim_device), None)


def make_driver(role: str, dev, endpoints: dict | None = None, sim_options: dict | None = None):
    """Construct (not open) the driver of one ``DeviceSection`` (see :func:`device_settings`)."""
    cls = registry.driver_class(role, dev.driver)
    model = getattr(cls, "Settings", None)
    ep = None
    if dev.sim_device is not None and endpoints is not None:
        if dev.sim_device not in endpoints:
            raise ConfigError(f"the simulator has no device {dev.sim_device!r} "
                              f"(running: {sorted(endpoints)})", field=f"{dev.name}.sim_device")
        ep = endpoints[dev.sim_device]
    settings = device_settings(dev, model, ep, sim_options)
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

    def make(role, dev):
        return make_driver(role, dev, endpoints, sim_device_options(cfg, dev))

    return Hardware(table=make("table", hw.table),
                    supplies={h.name: make("heater", h) for h in hw.heaters},
                    sensor=make("sensor", hw.sensor))


def backup_factory(cfg, endpoints: dict | None = None):
    """A callable opening second connections to the table and supplies, for the watchdog."""
    def open_backup():
        hw = cfg.hardware
        table = make_driver("table", hw.table, endpoints, sim_device_options(cfg, hw.table)).open()
        sup = {h.name: make_driver("heater", h, endpoints, sim_device_options(cfg, h)).open()
               for h in hw.heaters}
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
