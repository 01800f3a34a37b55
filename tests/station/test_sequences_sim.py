"""The sequences against the real table and supply simulators (Modbus TCP, SCPI over TCP), with
the sensor as an in-process rendering double until the CAN sensor simulator is wired in.

Each fault ends in the safe state, asserted on the simulators (outputs off, axes stopped), with
the right outcome and a complete journal."""
import json

import pytest

from drivers.sim.launcher import start_simulators
from host import paramblock
from host.station.config import parse_config
from host.station.record import Outcome, load_record, sha256_file
from host.station.runner import Station
from tests.station.fakes import RenderingSensor
from tests.station.simrig import TriggerLog, assert_sim_safe, sigint_soon

SIM_YAML_FULL = open("station_config/sim.yaml").read()
# reports are the reports area's; the station tests only check that they are produced (one test)
SIM_YAML = SIM_YAML_FULL.replace("report_formats: [html, pdf, json]", "report_formats: []")
assert SIM_YAML != SIM_YAML_FULL


@pytest.fixture(scope="module")
def sims():
    loaded = parse_config(SIM_YAML, "station_config/sim.yaml", check_drivers=False)
    with start_simulators(loaded.config.simulator) as sim:
        yield sim


@pytest.fixture
def station(sims, tmp_path):
    sims.control.call("reset")
    made = {}

    def make(text=SIM_YAML, serial="SN-SIM-1", log=None):
        loaded = parse_config(text, "station_config/sim.yaml", check_drivers=False)
        log = log or TriggerLog()

        def sensor(control):
            made["sensor"] = RenderingSensor(control, serial=serial)
            return made["sensor"]

        st = Station(loaded, runs_dir=str(tmp_path / "runs"), sensor=sensor, events=log,
                     sim_endpoints={"endpoints": sims.endpoints,
                                    "control": sims.control_endpoint})
        st.log = log
        st.made = made
        return st
    return make


def _run(st, serial="SN-SIM-1", sequence="calibrate"):
    with st:
        _, recs = st.run_batch(sequence, [serial], operator="tester")
    return recs[0]


def test_calibrate_passes_and_stores_everything(station, sims):
    st = station(SIM_YAML_FULL.replace("report_formats: [html, pdf, json]", "report_formats: [json]"))
    rec = _run(st)
    assert rec.outcome is Outcome.PASS, rec.failure
    assert_sim_safe(sims.control)
    rd = st.runs_dir / rec.run_id
    disk = load_record(rd)
    assert disk.outcome is Outcome.PASS and disk.unit.serial_read == "SN-SIM-1"
    # every attachment exists with the recorded hash
    names = {a.name for a in disk.attachments}
    assert {"config", "events", "observations", "holdout", "detections", "frames_index", "thermal",
            "reference", "result", "block", "verification", "residuals"} <= names
    for a in disk.attachments:
        assert sha256_file(rd / a.path) == a.sha256
    # the unit's active block is byte for byte the uploaded block
    block = (rd / "block.bin").read_bytes()
    assert st.made["sensor"].active == block
    assert paramblock.decode(block).serial == "SN-SIM-1"
    # each pose at most once, fit and held-out sets disjoint
    journal = [json.loads(l) for l in open(rd / "journal.jsonl")]
    poses = [e["pose"] for e in journal if e["kind"] in ("pose_captured", "pose_skipped")]
    assert len(poses) == len(set(poses)) == 684
    obs = (rd / "observations.csv").read_text().splitlines()
    hold = (rd / "holdout.csv").read_text().splitlines()
    assert obs[0] == "pose,omega_x_deg,omega_z_deg,target,u,v"
    assert not {l.split(",")[0] for l in obs[1:]} & {l.split(",")[0] for l in hold[1:]}
    assert disk.summary["verify_mre_px"] < 0.35 and disk.upload.readback_equal
    m = disk.measurement("verify_mre_px")
    assert m.units == "px" and m.high == 0.35 and m.outcome is Outcome.PASS
    # the results store
    db = st.__class__  # noqa: F841 - store is closed; reopen
    from host.station.store import Store

    s = Store(st.db_path)
    try:
        assert s.run(rec.run_id)["outcome"] == "PASS"
        assert len(s.uploads_of("SN-SIM-1")) == 1
        assert s.uploads_of("SN-SIM-1")[0]["block_crc32"] == paramblock.decode(block).crc32
    finally:
        s.close()
    assert rec.cycle_time["virtual_s"] > 600     # thermal wait + 684-pose sweep, virtual
    assert (rd / "report.json").is_file()        # written by reports at the end of the run
    assert list((st.runs_dir / "batches").glob("*/batch.json"))


def test_wrong_serial_fails_before_any_heat(station, sims):
    st = station(serial="SN-OTHER")
    rec = _run(st, serial="SN-SIM-1")
    assert rec.outcome is Outcome.FAIL
    assert rec.failure.step == "identify" and rec.failure.measurement == "serial_match"
    assert "SN-OTHER" in rec.failure.message
    assert rec.step("heaters_on").outcome is Outcome.SKIPPED
    assert_sim_safe(sims.control)
    st_ = sims.control.state()
    assert all(h["voltage_set_v"] == 0.0 for h in st_["heaters"].values())


def test_heater_never_stabilises(station, sims):
    st = station()
    st.log.on("step_start", lambda d: d.get("step") == "thermal_stability",
              lambda: sims.control.set_fault("never_stable", target=2))
    rec = _run(st)
    assert rec.outcome is Outcome.FAIL
    f = rec.failure
    assert f.step == "thermal_stability" and "target 2" in f.message and "target 1" not in f.message
    assert rec.step("thermal_stability").data["unstable_heaters"] == [2]
    assert rec.step("sweep").outcome is Outcome.SKIPPED
    assert_sim_safe(sims.control)


def test_table_fault_mid_sweep(station, sims):
    st = station()
    st.log.on("progress", lambda d: d.get("task") == "poses" and d.get("done", 0) >= 120,
              lambda: sims.control.set_fault("following_error", axis="z"))
    rec = _run(st)
    assert rec.outcome is Outcome.ERROR
    s = rec.step("sweep")
    assert s.outcome is Outcome.ERROR and s.error.type == "HardwareFault"
    assert rec.failure.step == "sweep"
    assert_sim_safe(sims.control)
    # nothing lost: every pose journaled before the fault is in observations.csv
    rd = st.runs_dir / rec.run_id
    journal = [json.loads(l) for l in open(rd / "journal.jsonl")]
    rows = sum(len(e["rows"]) for e in journal if e["kind"] == "pose_captured" and e["set"] == "fit")
    assert rows == len((rd / "observations.csv").read_text().splitlines()) - 1 > 0


PHASES = ["identify", "home", "heaters_on", "thermal_stability", "sweep", "calibrate",
          "upload", "verify"]


@pytest.mark.parametrize("phase", PHASES)
def test_ctrl_c_in_every_phase(station, sims, phase):
    st = station()
    st.log.on("step_start", lambda d: d.get("step") == phase, lambda: sigint_soon(0.005))
    rec = _run(st)
    assert rec.outcome is Outcome.ABORTED
    # the step running when Ctrl-C landed is ABORTED (or, between two steps, the run says where)
    aborted = [s.name for s in rec.steps if s.outcome is Outcome.ABORTED]
    assert aborted or "abort" in rec.failure.message, [(s.name, s.outcome) for s in rec.steps]
    where = aborted[0] if aborted else rec.failure.step
    assert rec.failure.step == where
    names = [s.name for s in rec.steps]
    assert names.index(where) >= names.index(phase)
    assert rec.step("heaters_off").outcome is Outcome.PASS
    assert_sim_safe(sims.control)
    disk = load_record(st.runs_dir / rec.run_id)
    assert disk.outcome is Outcome.ABORTED
