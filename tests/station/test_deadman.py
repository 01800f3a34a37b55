"""The dead man's switch (host.station.deadman) against the real simulators: disarmed, it exits
without touching the hardware; when its pipe ends without ``disarm`` (the station process died),
it opens its own connections and drives the safe state, and logs it. (kill -9 of a whole
`irhs run` mid-sweep: tests/station/test_resume.py.)"""
import time

import pytest

from drivers.sim.launcher import start_simulators
from host.station.deadman import DeadMan
from host.station.hardware import backup_factory
from tests.station.simcfg import small_config
from tests.station.simrig import assert_sim_safe

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("deadman")
    loaded, _text = small_config(tmp)
    with start_simulators(loaded.config.simulator) as sim:
        yield loaded, sim


def _heaters_on(loaded, sim):
    """Switch every supply output on through the real drivers (as a run's heaters_on step)."""
    table, supplies = backup_factory(loaded.config, sim.endpoints)()
    try:
        for sup in supplies.values():
            sup.set_protection(1, 26.0, 3.0)
            sup.set_output(1, 5.0, 0.5)
            sup.output_on(1)
    finally:
        for d in [table, *supplies.values()]:
            d.close()
    assert any(h["output_on"] for h in sim.control.state()["heaters"].values())


def test_disarmed_it_leaves_the_hardware_alone(rig, tmp_path):
    loaded, sim = rig
    sim.control.call("reset")
    dm = DeadMan(loaded, sim.endpoints, 5.0, tmp_path / "deadman.log")
    _heaters_on(loaded, sim)
    dm.disarm()
    assert dm.proc.returncode == 0
    time.sleep(0.3)
    assert any(h["output_on"] for h in sim.control.state()["heaters"].values())
    assert not (tmp_path / "deadman.log").exists()
    sim.control.call("reset")


def test_pipe_ends_without_disarm_drives_the_safe_state(rig, tmp_path):
    loaded, sim = rig
    sim.control.call("reset")
    log = tmp_path / "deadman.log"
    dm = DeadMan(loaded, sim.endpoints, 5.0, log)
    _heaters_on(loaded, sim)
    dm.proc.stdin.close()                     # what the kernel does when the station dies
    assert dm.proc.wait(timeout=30) == 0
    assert_sim_safe(sim.control)
    assert "safe state driven" in log.read_text()


def test_unreachable_hardware_is_logged_not_hidden(tmp_path):
    loaded, _ = small_config(tmp_path)
    eps = None            # no simulators running: the simulated devices cannot be reached
    dm = DeadMan(loaded, eps, 2.0, tmp_path / "deadman.log")
    dm.proc.stdin.close()
    assert dm.proc.wait(timeout=30) == 1
    assert "safe state problems" in (tmp_path / "deadman.log").read_text()
