"""The simulator host itself: models (in process), config validation, launcher and `irhs sim`."""
from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from pydantic import ValidationError

from drivers.sim.clock import VirtualClock
from drivers.sim.config import AxisConfig, SimConfig
from drivers.sim.launcher import start_simulators
from drivers.sim.motion import Axis
from drivers.sim.world import World

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_trapezoid_and_triangle_profiles():
    ax = Axis("x", AxisConfig(speed_max_dps=10, accel_max_dps2=20, settle_s=0.5, repeatability_arcsec=0),
              np.random.default_rng(0))
    ax.homed = True
    ax.rest_deg = 0.0
    ax.start_move(0.0, 30.0)                 # 0.5 s accel, 2.5 s cruise, 0.5 s decel
    assert ax.end_t_s == pytest.approx(3.5)
    assert ax.pos_at(0.5) == pytest.approx(2.5) and ax.velocity_at(1.0) == pytest.approx(10.0)
    assert ax.moving(3.4) and not ax.moving(3.5)
    assert not ax.in_position(3.7) and ax.in_position(4.0)
    assert ax.encoder_deg(4.0) == pytest.approx(30.0)
    ax.start_move(10.0, 31.0)                # 1 deg: triangle, 2*sqrt(1/20) s
    assert ax.end_t_s - 10.0 == pytest.approx(2 * math.sqrt(1 / 20))


def test_repeatability_bounded_and_seeded():
    def offsets(seed):
        ax = Axis("z", AxisConfig(repeatability_arcsec=3.0), np.random.default_rng(seed))
        ax.homed = True
        out = []
        for k in range(200):
            ax.start_move(10.0 * k, float(k % 7))
            out.append(ax.offset_deg * 3600)
        return np.array(out)

    a = offsets(1)
    assert np.all(np.abs(a) <= 3.0) and a.std() > 0.8
    assert np.array_equal(a, offsets(1)) and not np.array_equal(a, offsets(2))


def test_limit_switch_stops_axis_with_fault():
    ax = Axis("x", AxisConfig(limit_pos_deg=20.0, repeatability_arcsec=0), np.random.default_rng(0))
    ax.homed = True
    ax.start_move(0.0, 50.0)
    ax.update(100.0)
    assert ax.faults == 0x01 and ax.pos_at(100.0) == pytest.approx(20.0, abs=1e-6)


def test_clock_instant_and_real_time():
    c0 = VirtualClock(0)
    c0.sleep(100.0)
    assert c0.now_s() == pytest.approx(100.0)
    c1 = VirtualClock(1)
    t = time.monotonic()
    c1.sleep(0.05)
    assert time.monotonic() - t >= 0.05 and c1.now_s() >= 0.05
    c1.advance(10)
    assert c1.now_s() >= 10.05


def test_heater_first_order_lag_in_world():
    w = World(SimConfig())
    w.supply_set(1, ovp_v=30, ocp_a=3, voltage_set_v=24, current_set_a=3, output_on=True)
    assert w.heater_on(1) and not w.heater_on(2)
    w.clock.advance(240.0)
    assert w.heater_temp_c(1) == pytest.approx(25 + 288 * (1 - math.exp(-1)), abs=1e-6)
    with pytest.raises(ValueError, match="1-based"):
        w.heater_temp_c(0)


@pytest.mark.parametrize("cfg, msg", [
    ({"devices": [{"kind": "nope", "name": "a"}]}, "unknown device kind 'nope'"),
    ({"devices": [{"kind": "table_rtu", "name": "t", "word_order": "middle"}]}, "word_order"),
    ({"devices": [{"kind": "table_ascii", "name": "t"}, {"kind": "table_rtu", "name": "t"}]}, "duplicate"),
    ({"faults": [{"kind": "stall"}]}, "needs 'axis'"),
    ({"time_scale": -1}, "greater than or equal"),
    ({"faults": [{"kind": "sensor_reset", "sid": 0x22}]}, "needs 'device'"),
    ({"devices": [{"kind": "sensor_slcan", "name": "s"}],
      "faults": [{"kind": "sensor_reset", "device": "s"}]}, "needs 'sid'"),
    ({"faults": [{"kind": "drop", "device": "no_such"}]}, "no device 'no_such'"),
])
def test_bad_sim_config_named(cfg, msg):
    with pytest.raises(ValidationError, match=msg):
        SimConfig.model_validate(cfg)


def test_handle_stop_closes_every_port():
    with start_simulators({"devices": [{"kind": "table_ascii", "name": "t"}]}) as sim:
        port = sim.endpoint("t")["port"]
        assert sim.control.ping()
    assert sim.process.returncode == 0
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", port), timeout=1).close()


def test_initial_fault_from_config_and_little_word_order():
    from drivers import registry
    from drivers.errors import ProtocolError

    cfg = {"devices": [{"kind": "table_modbus_tcp", "name": "t", "word_order": "little"}],
           "faults": [{"kind": "exception", "code": 2, "count": 1}]}
    with start_simulators(cfg) as sim:
        ep = sim.endpoint("t")
        drv = registry.create("table", "modbus_tcp", {"host": ep["host"], "port": ep["port"],
                                                      "word_order": "little", "timeout_s": 0.5})
        with pytest.raises(ProtocolError) as err:
            drv.open()                 # the model-id read gets the injected exception
        assert err.value.code == 2 and "illegal data address" in str(err.value)
        drv.close()
        with drv:
            drv.home(2)
            drv.move_to(-2.5, -200.0)
            assert drv.wait_in_position(2).omega_z_deg == pytest.approx(-200.0, abs=1e-4)
        assert sim.control.table_pose_deg()[1] == pytest.approx(-200.0, abs=3 / 3600)


def test_irhs_sim_up_status_and_clean_stop(tmp_path):
    state = tmp_path / "sim.json"
    cfg = tmp_path / "station.yaml"
    cfg.write_text("station: {station_id: X}\nsimulator:\n  time_scale: 0\n  seed: 3\n")
    env = dict(os.environ, PYTHONPATH=ROOT)
    up = subprocess.Popen([sys.executable, "-m", "host.cli", "sim", "up", "--config", str(cfg),
                           "--state-file", str(state)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          env=env, cwd=ROOT, text=True)
    try:
        deadline = time.monotonic() + 20
        while not state.exists() and time.monotonic() < deadline and up.poll() is None:
            time.sleep(0.1)
        assert state.exists(), up.stderr.read() if up.poll() is not None else "no state file"
        host_pid = json.loads(state.read_text())["pid"]
        st = subprocess.run([sys.executable, "-m", "host.cli", "sim", "status", "--state-file", str(state)],
                            capture_output=True, text=True, env=env, cwd=ROOT, timeout=20)
        assert st.returncode == 0 and "virtual time 0.000 s" in st.stdout and "table_rtu: socket://" in st.stdout
    finally:
        up.send_signal(signal.SIGTERM)
        out, _ = up.communicate(timeout=20)
    assert up.returncode == 0 and "table_tcp" in out and "stopping" in out
    assert not state.exists()
    with pytest.raises(ProcessLookupError):
        for _ in range(50):
            os.kill(host_pid, 0)
            time.sleep(0.1)


def test_irhs_sim_bad_config_exit_2(tmp_path):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("simulator:\n  devices:\n    - {kind: table_tcpx, name: t}\n")
    r = subprocess.run([sys.executable, "-m", "host.cli", "sim", "up", "--config", str(cfg)],
                       capture_output=True, text=True, cwd=ROOT, env=dict(os.environ, PYTHONPATH=ROOT), timeout=30)
    assert r.returncode == 2 and "simulator.devices" in r.stderr and "table_tcpx" in r.stderr
    assert "Traceback" not in r.stderr


def test_rd60xx_over_modbus_tcp_gateway_single_unit():
    from drivers import registry
    from drivers.errors import ProtocolError

    cfg = {"devices": [{"kind": "supply_rd60xx", "name": "r", "framer": "socket", "units": {5: 2}}]}
    with start_simulators(cfg) as sim:
        role, drv, st = sim.driver_settings("r")
        assert st["units"] == [{"channel": 2, "unit_id": 5, "host": "127.0.0.1", "tcp_port": sim.endpoint("r")["port"]}]
        with registry.create(role, drv, {**st, "timeout_s": 0.5}) as s:
            assert s.channels == (2,)
            s.set_protection(2, 30.0, 3.0)
            s.set_output(2, 12.0, 3.0)
            s.output_on(2)
            assert s.read(2).power_w == pytest.approx(12.0, abs=0.05)      # 12 V on 12 ohm
            assert sim.control.state()["heaters"]["2"]["output_on"]
            assert s.safe_state() == []
        wrong = registry.create(role, drv, {"units": [{"channel": 1, "unit_id": 9, "host": "127.0.0.1",
                                                       "tcp_port": sim.endpoint("r")["port"]}], "timeout_s": 0.5})
        with pytest.raises(ProtocolError):     # no unit 9 on that gateway
            wrong.open()


def test_control_client_shared_by_threads():
    import threading

    with start_simulators({"devices": []}) as sim:
        errors, done = [], []

        def worker():
            try:
                for _ in range(50):
                    assert sim.control.advance(1.0) > 0
                    assert isinstance(sim.control.state()["time_s"], float)
                done.append(1)
            except Exception as exc:  # noqa: BLE001 - collected for the assertion
                errors.append(exc)
        threads = [threading.Thread(target=worker) for _ in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        assert not errors and len(done) == 4
        assert sim.control.now_s() == pytest.approx(200.0)
