"""`irhs run` when the operator's terminal or SSH session goes away (SIGHUP) in the sweep: the run
ends ABORTED (exit 130) with the heaters off and the axes stopped on the simulators and a
complete record, as for SIGTERM (the default action would kill it with the heaters on)."""
import signal

import pytest

from host.station.record import Outcome, load_record
from tests.station.simrig import assert_sim_safe
from tests.station.test_cli_signals import _start, _wait_for_poses, sims  # noqa: F401 (fixture)

pytestmark = pytest.mark.timeout(120)


def test_sighup_aborts_to_the_safe_state(sims, tmp_path):  # noqa: F811
    sims.control.call("reset")
    runs = tmp_path / "runs"
    p = _start(sims, runs, "--serial", "IRHS-T-0001")
    rd = _wait_for_poses(runs, 8)
    p.send_signal(signal.SIGHUP)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert "Traceback" not in err
    assert_sim_safe(sims.control)
    rec = load_record(rd)
    assert rec.outcome is Outcome.ABORTED
    sweep = rec.step("sweep")
    assert sweep.outcome is Outcome.ABORTED and "SIGHUP" in sweep.message
    assert rec.step("heaters_off").outcome is Outcome.PASS
