"""Fixtures of the driver tests: one simulator host per test module (out of process, 127.0.0.1,
ephemeral ports, instant clock), reset to power-on before each test, and the real drivers wired to
its endpoints over their real transports."""
from __future__ import annotations

import pytest

from drivers import registry
from drivers.sim.launcher import start_simulators

TABLE_DRIVERS = ("modbus_tcp", "modbus_rtu", "ascii")
SUPPLY_DRIVERS = ("scpi", "rd60xx")
SIM_NAME = {"modbus_tcp": "table_tcp", "modbus_rtu": "table_rtu", "ascii": "table_ascii",
            "scpi": "supply_scpi", "rd60xx": "supply_rd60xx"}
TIMEOUT_S = 0.3


def driver_settings(sim, driver: str, **extra) -> dict:
    role, drv, settings = sim.driver_settings(SIM_NAME[driver])
    assert drv == driver
    return {**settings, "timeout_s": TIMEOUT_S, **extra}


@pytest.fixture(scope="module")
def sim():
    with start_simulators({"time_scale": 0, "seed": 7}) as handle:
        yield handle


@pytest.fixture
def ctl(sim):
    """The control client, with the world reset to power-on."""
    sim.control.reset()
    yield sim.control
    sim.control.clear_faults()


def _open_driver(request, sim, role):
    drv = registry.create(role, request.param, driver_settings(sim, request.param))
    drv.sim_name = SIM_NAME[request.param]
    return drv


@pytest.fixture(params=TABLE_DRIVERS)
def table(request, sim, ctl):
    with _open_driver(request, sim, "table") as drv:
        yield drv


@pytest.fixture(params=SUPPLY_DRIVERS)
def supply(request, sim, ctl):
    with _open_driver(request, sim, "heater") as drv:
        yield drv
