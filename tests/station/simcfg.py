"""A small variant of station_config/sim.yaml for the sequence tests against the real simulators:
the same devices and protocols (table over Modbus TCP, SCPI supply, sensors over slcan/CAN running
the firmware), but a coarse pose plan and fast heaters, so a whole calibrate run takes seconds."""
from __future__ import annotations

import copy

import yaml

from host.station.config import parse_config

BASE_TEXT = open("station_config/sim.yaml").read()


def deep_update(d: dict, upd: dict) -> dict:
    out = copy.deepcopy(d)
    for k, v in upd.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_update(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def small_config_data(tmp_path, **updates) -> dict:
    data = yaml.safe_load(BASE_TEXT)
    truth = tmp_path / "truth"
    small = {
        "station": {"report_formats": []},
        "simulator": {
            "heaters": {"targets": [{"tau_s": 20.0}, {"tau_s": 20.0}, {"tau_s": 20.0}]},
            "devices": [
                {"kind": "table_modbus_tcp", "name": "table_tcp"},
                {"kind": "supply_scpi", "name": "supply_scpi"},
                {"kind": "sensor_slcan", "name": "unit1", "serial": "IRHS-T-0001", "seed": 1,
                 "truth_path": str(truth / "IRHS-T-0001.json")},
                {"kind": "sensor_slcan", "name": "unit2", "serial": "IRHS-T-0002", "seed": 2,
                 "truth_path": str(truth / "IRHS-T-0002.json")},
                # never calibrated by any test: the uncalibrated-unit cases
                {"kind": "sensor_slcan", "name": "unit3", "serial": "IRHS-T-0003", "seed": 3,
                 "truth_path": str(truth / "IRHS-T-0003.json")},
            ],
        },
        "pose_plan": {"omega_x": {"start_deg": 20, "stop_deg": 80, "step_deg": 10},
                      "omega_z": {"start_deg": 0, "stop_deg": 315, "step_deg": 45},
                      "holdout_every": 5,
                      "reference": {"every_n_poses": 15, "max_drift_px": 0.25}},
        "estimator": {"refit_every_points": 10},
        "thermal": {"sample_period_s": 10, "window_s": 60, "timeout_s": 400},
        "limits": {"n_points": {"units": "count", "low": 30},
                   "verify_n_points": {"units": "count", "low": 5}},
    }
    return deep_update(deep_update(data, small), updates)


def small_config(tmp_path, **updates):
    """(LoadedConfig, its YAML text) of the small test station."""
    text = yaml.safe_dump(small_config_data(tmp_path, **updates), sort_keys=False)
    return parse_config(text, str(tmp_path / "sim_small.yaml")), text


#: a shorter plan of the small station (7 x 6 = 42 poses instead of 7 x 8 = 56) for the tests whose
#: assertions do not depend on the plan's size (a fault or a limit at one step, an abort): still
#: enough for every check (51-52 fit points on units 1 and 2, limit 30; held-out points for the
#: verification), about 1.5 s less sweep per run. ``small_config(tmp, **SHORT_PLAN)``
SHORT_PLAN = {"pose_plan": {"omega_z": {"start_deg": 0, "stop_deg": 300, "step_deg": 60}}}
