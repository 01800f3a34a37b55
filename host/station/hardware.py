"""The station's hardware bundle, built from the config through ``drivers.registry`` only.

On a simulated station the simulator host is started first (``drivers.sim.launcher``) and each
device with a ``sim_device`` gets its address from that device's endpoint.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from drivers import registry
from drivers.errors import DriverConfigError, DriverError
from host.errors import ConfigError, SafetyError

ROLE_OF = {"table": "table", "heaters": "heater", "sensor": "sensor"}


def device_settings(dev, model=None, endpoint: dict | None = None,
                    sim_options: dict | None = None) -> dict:
    """The settings one driver is constructed with: the configured ``dev.settings``, its
    ``name`` defaulting to the configured device name (driver errors then name it), and on a
    simulated station what the simulated device dictates, from its ``endpoint`` (``{"kind",
    "host", "port", "url", ...}``) and ``sim_options`` through
    ``drivers.sim.launcher.driver_settings_for``: its address (a sensor's CAN channel and bus
    timing), an RD60xx supply's ``units`` list. A simulated device whose kind needs another
    driver than the configured one, or that no real driver is known for, is a ConfigError."""
    settings = dict(dev.settings)
    fields = getattr(model, "model_fields", {})
    if "name" in fields:
        settings.setdefault("name", dev.name)
    if endpoint is None:
        return settings
    from drivers.sim.launcher import driver_settings_for

    try:
        _role, driver, filled = driver_settings_for(endpoint, sim_options)
    except DriverConfigError as exc:
        raise ConfigError(str(exc), field=f"{dev.name}.sim_device", value=dev.sim_device) from exc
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


def config_driver(cfg, role: str, dev, endpoints: dict | None = None):
    """Construct (not open) the driver of ``dev``, a device section of ``cfg``, with its simulator
    options (:func:`make_driver`)."""
    return make_driver(role, dev, endpoints, sim_device_options(cfg, dev))


def build_hardware(cfg, endpoints: dict | None = None) -> Hardware:
    hw = cfg.hardware
    return Hardware(table=config_driver(cfg, "table", hw.table, endpoints),
                    supplies={h.name: config_driver(cfg, "heater", h, endpoints)
                              for h in hw.heaters},
                    sensor=config_driver(cfg, "sensor", hw.sensor, endpoints))


def _close_all(drivers) -> None:
    for d in drivers:
        try:
            d.close()
        except Exception:  # noqa: BLE001 - close every driver
            pass


def backup_factory(cfg, endpoints: dict | None = None):
    """A callable opening second connections to the table and supplies, for the watchdog. A
    partial failure closes the connections it opened (none leaks) and re-raises."""
    def open_backup():
        hw = cfg.hardware
        opened = []
        try:
            table = config_driver(cfg, "table", hw.table, endpoints)
            opened.append(table.open())
            sup = {}
            for h in hw.heaters:
                sup[h.name] = config_driver(cfg, "heater", h, endpoints)
                opened.append(sup[h.name].open())
        except BaseException:
            _close_all(opened)
            raise
        return table, sup
    return open_backup


def open_safely(hwb: Hardware, *, action_timeout_s: float) -> Hardware:
    """Open the bundle so that no failure leaves heaters powered: the table and the supplies
    first, then their safe state (outputs off, axes stopped: after a crash or a power loss of the
    PC they may still be on), the sensor last. If any driver fails to open, whatever did open is
    driven to the safe state and closed, then SafetyError (naming the safe state's problems, if
    any) is raised. Each safe-state action runs with ``action_timeout_s``."""
    from host.station.safety import SafetyController

    opened = []

    def safe_state_of_opened(reason: str) -> list[str]:
        table = hwb.table if any(d is hwb.table for d in opened) else None
        sup = {n: s for n, s in hwb.supplies.items() if any(d is s for d in opened)}
        return SafetyController(table, sup, action_timeout_s=action_timeout_s).safe_state(reason)

    try:
        for d in [hwb.table, *hwb.supplies.values()]:
            d.open()
            opened.append(d)
        safe_state_of_opened("opening the station, before the sensor")
        hwb.sensor.open()
    except BaseException as exc:
        problems = safe_state_of_opened("a driver failed to open")
        _close_all(opened + [hwb.sensor])
        if isinstance(exc, (DriverError, OSError)):
            extra = ("; the safe state of the opened drivers failed too: " + "; ".join(problems)
                     if problems else "")
            raise SafetyError(f"cannot connect to the station hardware: {exc}{extra}") from exc
        raise
    return hwb


def open_hardware(cfg, endpoints: dict | None = None) -> Hardware:
    """Build and open every driver through :func:`open_safely` (table and supplies first and in
    their safe state, the sensor last; a failure safe-states and closes what opened, then raises
    SafetyError)."""
    return open_safely(build_hardware(cfg, endpoints),
                       action_timeout_s=cfg.safety.teardown_timeout_s)
