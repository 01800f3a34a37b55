"""Driver registry: config names -> driver classes, imported lazily (python-can's BACKENDS style),
so a missing vendor library fails only when that driver is chosen.

Drivers register here by adding a line to the table for their role.
"""
from __future__ import annotations

import importlib

from drivers.errors import DriverConfigError

# role -> driver name -> (module, class)
BACKENDS: dict[str, dict[str, tuple[str, str]]] = {
    "table": {},
    "heater": {},
    "sensor": {},
}


def driver_class(role: str, name: str):
    try:
        module_name, class_name = BACKENDS[role][name]
    except KeyError:
        known = ", ".join(sorted(BACKENDS.get(role, {}))) or "none"
        raise DriverConfigError(f"unknown {role} driver {name!r} (known: {known})") from None
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise DriverConfigError(f"{role} driver {name!r} cannot be loaded: {exc}") from exc
    return getattr(module, class_name)


def create(role: str, name: str, settings):
    """Construct (not open) the driver ``name`` for ``role`` from its validated settings."""
    return driver_class(role, name)(settings)
