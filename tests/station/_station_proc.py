"""A station process for the kill -9 / resume tests: runs ``calibrate`` (or resumes a run) against
simulators started by the test, with the in-process rendering sensor double.

    python -m tests.station._station_proc ENDPOINTS.json RUNS_DIR SERIAL [RESUME_RUN_ID]
"""
import json
import sys

from host.station.config import parse_config
from host.station.events import EventLog
from host.station.runner import Station
from tests.station.fakes import RenderingSensor


def main():
    eps, runs, serial = sys.argv[1], sys.argv[2], sys.argv[3]
    resume = sys.argv[4] if len(sys.argv) > 4 else None
    text = open("station_config/sim.yaml").read().replace("report_formats: [html, pdf, json]",
                                                          "report_formats: []")
    loaded = parse_config(text, "station_config/sim.yaml", check_drivers=False)
    with Station(loaded, runs_dir=runs, sim_endpoints=json.load(open(eps)),
                 sensor=lambda c: RenderingSensor(c, serial=serial, deterministic=True),
                 events=EventLog(terminal=None)) as st:
        if resume:
            rec = st.run_unit("calibrate", serial, operator="tester", resume=resume)
        else:
            _, recs = st.run_batch("calibrate", [serial], operator="tester")
            rec = recs[0]
    print(json.dumps({"run_id": rec.run_id, "outcome": rec.outcome.value}))


if __name__ == "__main__":
    main()
