"""Driver registry: config names -> driver classes, imported lazily (python-can's BACKENDS style),
so a missing vendor library fails only when that driver is chosen.

Drivers register here by adding a line to the table for their role.
"""
from __future__ import annotations

import importlib

from drivers.errors import DriverConfigError

# role -> driver name -> (module, class)
BACKENDS: dict[str, dict[str, tuple[str, str]]] = {
    "table": {
        "modbus_tcp": ("drivers.table_modbus", "ModbusTable"),
        "modbus_rtu": ("drivers.table_modbus", "ModbusRtuTable"),
        "ascii": ("drivers.table_ascii", "AsciiTable"),
    },
    "heater": {
        "scpi": ("drivers.heater_scpi", "ScpiSupply"),
        "rd60xx": ("drivers.heater_rd60xx", "Rd60xxSupply"),
    },
    "sensor": {
        "uds_can": ("drivers.sensor_can", "CanSensor"),
    },
}


def driver_class(role: str, name: str):
    try:
        module_name, class_name = BACKENDS[role][name]
    except KeyError as exc:
        known = ", ".join(sorted(BACKENDS.get(role, {}))) or "none"
        raise DriverConfigError(f"unknown {role} driver {name!r} (known: {known})") from exc
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise DriverConfigError(f"{role} driver {name!r} cannot be loaded: {exc}") from exc
    return getattr(module, class_name)


def settings_model(role: str, name: str):
    """The pydantic settings model of a driver (its class attribute ``Settings``)."""
    return driver_class(role, name).Settings


def create(role: str, name: str, settings):
    """Construct (not open) the driver ``name`` for ``role`` from its settings (a settings model
    instance, or a plain dict validated against the driver's ``Settings``)."""
    cls = driver_class(role, name)
    if isinstance(settings, dict) and hasattr(cls, "Settings"):
        from pydantic import ValidationError

        try:
            settings = cls.Settings.model_validate(settings)
        except ValidationError as exc:
            first = exc.errors()[0]
            loc = ".".join(str(p) for p in first["loc"]) or "settings"
            raise DriverConfigError(f"{role} driver {name!r}: settings.{loc}: {first['msg']}") from exc
    return cls(settings)
