"""`irhs run` as an operator runs it, against simulators started by the test: Ctrl-C twice in
the sweep, and SIGTERM, each end ABORTED (exit 130) with the heaters off and the axes stopped on
the simulators and a complete record; a bad serials file is an input error (exit 2)."""
import json
import signal
import subprocess
import sys
import time

import pytest

from drivers.sim.launcher import start_simulators
from host.station.record import Outcome, load_record
from tests.station.simcfg import small_config
from tests.station.simrig import assert_sim_safe

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def sims(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sim")
    loaded, text = small_config(tmp)
    (tmp / "sim_small.yaml").write_text(text)
    with start_simulators(loaded.config.simulator) as sim:
        (tmp / "endpoints.json").write_text(json.dumps({"endpoints": sim.endpoints,
                                                        "control": sim.control_endpoint}))
        sim.cli = ["--config", str(tmp / "sim_small.yaml"), "--sim-endpoints",
                   str(tmp / "endpoints.json")]
        yield sim


def _start(sims, runs, *extra):
    return subprocess.Popen([sys.executable, "-m", "host.cli", "run", *sims.cli, "--runs-dir",
                             str(runs), "--sequence", "calibrate", "--operator", "tester",
                             "--quiet", *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _wait_for_poses(runs, n, timeout_s=60):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        for d in runs.glob("2*") if runs.exists() else []:
            j = d / "journal.jsonl"
            if j.exists() and j.read_text().count('"pose_captured"') >= n:
                return d
        time.sleep(0.01)
    raise AssertionError("the sweep did not get going")


@pytest.mark.parametrize("signals", [[signal.SIGINT, signal.SIGINT], [signal.SIGTERM]],
                         ids=["ctrl_c_twice", "sigterm"])
def test_signals_abort_to_the_safe_state(sims, tmp_path, signals):
    sims.control.call("reset")
    runs = tmp_path / "runs"
    p = _start(sims, runs, "--serial", "IRHS-T-0001")
    rd = _wait_for_poses(runs, 8)
    for s in signals:
        p.send_signal(s)
        time.sleep(0.05)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert "Traceback" not in err
    assert_sim_safe(sims.control)
    rec = load_record(rd)
    assert rec.outcome is Outcome.ABORTED
    assert rec.step("sweep").outcome is Outcome.ABORTED
    assert rec.step("heaters_off").outcome is Outcome.PASS
    assert "ABORTED" in out


def test_bad_serials_file_is_exit_2(sims, tmp_path):
    f = tmp_path / "serials.txt"
    f.write_text("IRHS-T-0001\nthis has spaces\n")
    p = _start(sims, tmp_path / "runs", "--serials", str(f))
    out, err = p.communicate(timeout=60)
    assert p.returncode == 2 and f"{f}:2" in err and "Traceback" not in err
