"""File formats: OBS.csv validation, GUESS.json, RESULT.json and calib_results.txt round trips."""
import json

import numpy as np
import pytest

from host.calibration.estimator import calibrate
from host.calibration.obsio import (format_obs_csv, format_result_json, parse_guess_json,
                                    parse_model, parse_obs_csv, parse_ocam_txt, parse_result_json)
from host.calibration.simulation import simulate
from host.errors import InputError

HEADER = "pose,omega_x_deg,omega_z_deg,target,u,v\n"


def test_obs_round_trip_is_exact():
    noisy, _ = simulate(0.7, 4)
    back = parse_obs_csv(format_obs_csv(noisy))
    for name in ("pose", "omega_x_deg", "omega_z_deg", "target_idx0", "uv"):
        assert np.array_equal(getattr(back, name), getattr(noisy, name))


def test_obs_column_order_is_free_and_targets_become_0_based():
    text = "target,u,v,pose,omega_x_deg,omega_z_deg\n3,10.5,20.25,7,5,30\n"
    obs = parse_obs_csv(text)
    assert obs.target_idx0.tolist() == [2] and obs.pose.tolist() == [7]
    assert obs.uv.tolist() == [[10.5, 20.25]] and obs.omega_z_deg.tolist() == [30.0]


@pytest.mark.parametrize("text,where,what", [
    ("pose,omega_x_deg,omega_z_deg,target,u\n0,0,0,1,1\n", "field 'v'", "missing column"),
    (HEADER.strip() + ",w\n0,0,0,1,1,2,3\n", "field 'w'", "unexpected column"),
    (HEADER + "0,0,0,1,abc,2\n", "obs.csv:2, field 'u', value 'abc'", "not a number"),
    (HEADER + "0,0,0,1,1,2\n1,0,10,1,nan,2\n", "obs.csv:3, field 'u', value 'nan'", "not a finite"),
    (HEADER + "0,0,0,4,1,2\n", "obs.csv:2, field 'target', value 4", "unknown target id"),
    (HEADER + "0,0,0,0,1,2\n", "obs.csv:2, field 'target', value 0", "unknown target id"),
    (HEADER + "0,0,0,1,1,2\n0,0,0,1,3,4\n", "obs.csv:3", "duplicate (pose, target) row (first on line 2)"),
    (HEADER + "0,0,0,1,1,2\n0,5,0,2,3,4\n", "obs.csv:3", "pose 0 has other angles"),
    (HEADER + "0.5,0,0,1,1,2\n", "field 'pose'", "not an integer"),
    (HEADER + "0,0,0,1,1\n", "obs.csv:2", "expected 6 fields"),
    ("", "obs.csv:1", "empty file"),
    (HEADER, "obs.csv:1", "no data rows"),
])
def test_obs_errors_name_file_line_field_value(text, where, what):
    with pytest.raises(InputError) as exc:
        parse_obs_csv(text, "obs.csv", n_targets=3)
    msg = str(exc.value)
    assert where in msg and what in msg
    assert "\n" not in msg


def test_guess_json_defaults_and_errors():
    g = parse_guess_json('{"u0": 190, "targets": [[0, 0, 10], [1, 0, 10]], "phi_deg": 179.5}')
    assert g.u0 == 190 and g.v0 == 144 and g.targets.shape == (2, 3) and g.phi_deg == 179.5
    assert parse_guess_json("{}").f_px == pytest.approx(2300 / 17)
    for text, field in [('{"u00": 1}', "u00"), ('{"u0": "x"}', "u0"), ('{"targets": [[0, 0]]}',
                        "targets[0]"), ('{"width": 0}', "width"), ('{"f_mm": -1}', "f_mm"),
                        ('{"camera_xyz": [0, 0, NaN]}', "camera_xyz[2]")]:
        with pytest.raises(InputError, match=rf"g\.json.*field '{__import__('re').escape(field)}'"):
            parse_guess_json(text, "g.json")
    with pytest.raises(InputError, match="g.json:1.*not valid JSON"):
        parse_guess_json("{", "g.json")


def test_result_json_has_the_issue_keys_and_round_trips():
    noisy, _ = simulate(0.5, 1)
    res = calibrate(noisy)
    doc = json.loads(format_result_json(res))
    assert set(doc["intrinsics"]) == {"u0", "v0", "k", "s", "a0", "a2", "a3", "a4", "width", "height"}
    assert set(doc["extrinsics"]) == {"alpha_deg", "beta_deg", "phi_deg", "camera_xyz", "targets",
                                      "offset_form", "axis_order"}   # axis_order: our extension
    assert len(doc["extrinsics"]["targets"]) == 3 and doc["extrinsics"]["offset_form"] == "printed"
    assert doc["extrinsics"]["axis_order"] == "printed"
    assert {"u0", "a4", "alpha_deg", "camera_xyz", "targets"} <= set(doc["std"])
    assert doc["converged"] is True and doc["n_points"] == 665 and doc["iterations"] > 0
    assert doc["mre_px"] == pytest.approx(res.mre_px) and len(doc["cost_history"]) > 2
    model, ex = parse_result_json(format_result_json(res))
    assert model == res.intrinsics
    assert np.array_equal(ex.targets, res.extrinsics.targets)
    assert parse_model(format_result_json(res), "r.json") == res.intrinsics


def test_result_json_errors():
    with pytest.raises(InputError, match="r.json.*intrinsics"):
        parse_result_json('{"x": 1}', "r.json")
    with pytest.raises(InputError, match=r"field 'intrinsics.a0'"):
        parse_result_json('{"intrinsics": {"u0": 1, "v0": 1, "k": 1, "s": 0, "a0": "x", '
                          '"width": 10, "height": 10}}', "r.json")


def test_result_json_extrinsics_errors():
    base = ('{"intrinsics": {"u0": 1, "v0": 1, "k": 1, "s": 0, "a0": 100, "a2": 0, '
            '"width": 10, "height": 10}, "extrinsics": %s}')
    with pytest.raises(InputError, match=r"field 'extrinsics.targets'.*missing key"):
        parse_result_json(base % '{"camera_xyz": [0, 0, 1]}', "r.json")
    with pytest.raises(InputError, match=r"field 'extrinsics.offset_form'"):
        parse_result_json(base % ('{"targets": [[0, 0, 10]], "camera_xyz": [0, 0, 1], '
                                  '"alpha_deg": 0, "beta_deg": 0, "phi_deg": 180, '
                                  '"offset_form": "sideways"}'), "r.json")
    model, ex = parse_result_json(base % '"none"', "r.json")
    assert ex is None and model.order == 2


def test_ocam_txt_errors():
    good = ("5 -7.4e+02 0 8.8e-04 -1.0e-06 9.4e-10\n13 1 2 3 4 5 6 7 8 9 10 11 12 13\n"
            "630.1 958.3\n0.99 -0.01 0.01\n1208 1920\n")
    assert parse_ocam_txt(good).width == 1920
    bad = good.replace("5 -7.4e+02", "6 -7.4e+02")
    with pytest.raises(InputError, match="c.txt:1, field 'ss'.*count"):
        parse_ocam_txt(bad, "c.txt")
    with pytest.raises(InputError, match="expected 5 data lines"):
        parse_ocam_txt("\n".join(good.splitlines()[:3]), "c.txt")
    with pytest.raises(InputError, match="ss0 must be < 0"):
        parse_ocam_txt(good.replace("-7.4e+02", "7.4e+02"), "c.txt")
    with pytest.raises(InputError, match="c.txt:3.*not a number"):
        parse_ocam_txt(good.replace("630.1", "x630"), "c.txt")
    # the model-shape rule (one ray per pixel), as for RESULT.json: ss2 = +8.8e-3 makes
    # -ss(rho) turn over inside the image, so theta(rho) stops increasing
    with pytest.raises(InputError, match=r"c.txt:1, field 'ss\d'.*model-shape rule"):
        parse_ocam_txt(good.replace("8.8e-04", "-8.8e-03"), "c.txt")


def test_ocam_shape_rule_holds_for_the_real_files():
    from calib_reference import OCAM_FILES
    from host.calibration.obsio import load_model

    for f in OCAM_FILES:
        m = load_model(f)
        assert m.shape_failure_rho() is None


def test_result_to_ocam_txt_from_text_document_result_or_model():
    """One exporter for RESULT.json text, its loaded document, a CalibrationResult and a model:
    the same calib_results.txt, which reads back as the exact reparametrisation and whose
    world2cam agrees with our projection to the fitted inverse polynomial's error."""
    from host.calibration.models import OCamModel, camera_to_ocam_frame, scaramuzza_to_ocam
    from host.calibration.obsio import result_to_ocam_txt

    res = calibrate(simulate(0.3, 8)[0])
    text = format_result_json(res)
    outs = [result_to_ocam_txt(text), result_to_ocam_txt(json.loads(text)),
            result_to_ocam_txt(res), result_to_ocam_txt(res.intrinsics)]
    assert len({o[0] for o in outs}) == 1
    txt, err = outs[0]
    assert 0 < err < 1e-3
    back = parse_ocam_txt(txt)
    exact = scaramuzza_to_ocam(res.intrinsics)
    assert isinstance(back, OCamModel)
    assert np.allclose(back.params, exact.params, rtol=1e-15, atol=0)
    X = res.intrinsics.unproject(np.array([[30.0, 40.0], [200.0, 150.0], [350.0, 260.0]]))
    uv = res.intrinsics.project(X)[0]
    assert np.max(np.abs(back.project(camera_to_ocam_frame(X))[0] - uv)) < 1e-9
    assert np.max(np.abs(back.project_fast(camera_to_ocam_frame(X)) - uv)) < 1e-3
    with pytest.raises(InputError, match="intrinsics"):
        result_to_ocam_txt('{"extrinsics": {}}', "bad.json")
    with pytest.raises(InputError, match="not a calibration result"):
        result_to_ocam_txt(3.0)
