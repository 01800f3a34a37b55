"""kill -9 of the station in the middle of the sweep, then --resume: completes, no pose captured
twice, nothing journaled lost, the result equals an uninterrupted run's."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from drivers.sim.launcher import start_simulators
from host.calibration.estimator import calibrate
from host.calibration.obsio import read_obs_csv
from host.station.config import load_config
from host.station.record import Outcome, load_record
from sequences.common import guess_of

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def sims(tmp_path_factory):
    cfg = load_config("station_config/sim.yaml", check_drivers=False).config
    with start_simulators(cfg.simulator) as sim:
        p = tmp_path_factory.mktemp("eps") / "endpoints.json"
        p.write_text(json.dumps({"endpoints": sim.endpoints, "control": sim.control_endpoint}))
        sim.eps_file = str(p)
        yield sim


def _proc(sims, runs, serial, *resume):
    return subprocess.Popen([sys.executable, "-m", "tests.station._station_proc", sims.eps_file,
                             str(runs), serial, *resume], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _journal(rd):
    p = rd / "journal.jsonl"
    return [json.loads(l) for l in p.read_text().splitlines()] if p.exists() else []


def _result(rd):
    return json.loads((rd / "result.json").read_text())


def test_kill_9_mid_sweep_then_resume(sims, tmp_path):
    sims.control.call("reset")
    runs = tmp_path / "runs"
    p = _proc(sims, runs, "SN-RES-1")
    t0 = time.monotonic()
    rd = None
    while time.monotonic() - t0 < 120:
        dirs = list(runs.glob("2*")) if runs.exists() else []
        if dirs:
            rd = dirs[0]
            if sum(e["kind"] == "pose_captured" for e in _journal(rd)) >= 100:
                break
        time.sleep(0.02)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert rd is not None
    before = [e for e in _journal(rd) if e["kind"] == "pose_captured"]
    assert 100 <= len(before) < 336, len(before)
    assert load_record(rd).outcome is None           # crashed: no verdict written
    # the simulators were left as the crash left them (heaters on): resume re-establishes
    r = _proc(sims, runs, "SN-RES-1", rd.name)
    out, err = r.communicate(timeout=240)
    assert r.returncode == 0, err
    assert json.loads(out)["outcome"] == "PASS"
    rec = load_record(rd)
    assert rec.outcome is Outcome.PASS and rec.resumed == 1 and rec.interrupted_steps
    journal = _journal(rd)
    captured = [e["pose"] for e in journal if e["kind"] == "pose_captured"]
    assert len(captured) == len(set(captured)), "a pose was captured twice"
    # every pose journaled before the crash is kept unchanged
    after = {e["pose"]: e for e in journal if e["kind"] == "pose_captured"}
    for e in before:
        assert after[e["pose"]]["rows"] == e["rows"]
    # the CSV equals the journal (rebuilt on resume), and the result is the fit of exactly it
    obs = read_obs_csv(rd / "observations.csv")
    rows = [r for e in sorted(after.values(), key=lambda e: e["seq"]) if e["set"] == "fit"
            for r in e["rows"]]
    assert len(obs) == len(rows)
    cfg = load_config(rd / "config.yaml", check_drivers=False).config
    ref = calibrate(obs, guess_of(cfg), cfg.estimator.options())
    res = _result(rd)
    assert res["intrinsics"]["u0"] == pytest.approx(ref.intrinsics.u0, abs=1e-9)
    assert res["mre_px"] == pytest.approx(ref.mre_px, abs=1e-12)

    # an uninterrupted run of the same unit on the same simulators gives the same result
    sims.control.call("reset")
    u = _proc(sims, tmp_path / "runs2", "SN-RES-1")
    out, err = u.communicate(timeout=240)
    assert u.returncode == 0, err
    rd2 = next((tmp_path / "runs2").glob("2*"))
    res2 = _result(rd2)
    for k in ("u0", "v0", "k", "s", "a0"):
        assert res["intrinsics"][k] == pytest.approx(res2["intrinsics"][k], rel=1e-4, abs=2e-3), k
    assert res["n_points"] == res2["n_points"]
    assert abs(res["mre_px"] - res2["mre_px"]) < 2e-3
    assert np.isfinite(res["mre_px"])
