"""Table axis order: Eq. 4 as printed (R(X)R(Z)) vs the physical outer-X/inner-Z table (R(Z)R(X)).

The printed order keeps the targets (on B's Z axis) in a narrow azimuth strip of the image; the
physical order spreads them over the whole field. Both must be modelled end to end: geometry,
estimator, RESULT.json, renderer."""
from dataclasses import replace

import numpy as np
import pytest

from host.calibration import geometry, obsio, simulation
from host.calibration.estimator import CalibrationOptions, calibrate, identifiable_parameters, predict_uv, rre_px
from host.calibration.simulation import TABLE2_GUESS, TABLE2_TRUE_EXTRINSICS, TABLE2_TRUE_INTRINSICS

PHYSICAL = replace(TABLE2_TRUE_EXTRINSICS, axis_order="physical")


def _azimuth_spread_deg(obs):
    az = np.degrees(np.arctan2(obs.uv[:, 1] - TABLE2_TRUE_INTRINSICS.v0, obs.uv[:, 0] - TABLE2_TRUE_INTRINSICS.u0))
    hist, _ = np.histogram(az, bins=36, range=(-180, 180))
    return 10.0 * np.count_nonzero(hist)


def test_rotation_orders_differ_and_compose_as_documented():
    wx, wz = 30.0, 40.0
    Rx, Rz = geometry.rot_x(np.radians(wx)), geometry.rot_z(np.radians(wz))
    np.testing.assert_allclose(geometry.R_P_B(wx, wz), Rx @ Rz)
    np.testing.assert_allclose(geometry.R_P_B(wx, wz, "physical"), Rz @ Rx)
    assert not np.allclose(Rx @ Rz, Rz @ Rx)
    # arrays (the estimator's per-row path): the written-out products equal the matrix products
    rng = np.random.default_rng(2)
    wxa, wza = rng.uniform(-90, 90, 50), rng.uniform(0, 360, 50)
    Rxa, Rza = geometry.rot_x(np.radians(wxa)), geometry.rot_z(np.radians(wza))
    np.testing.assert_allclose(geometry.R_P_B(wxa, wza), Rxa @ Rza, rtol=0, atol=1e-15)
    np.testing.assert_allclose(geometry.R_P_B(wxa, wza, "physical"), Rza @ Rxa, rtol=0, atol=1e-15)
    assert geometry.R_P_B(wxa[:, None], wza[None, :5]).shape == (50, 5, 3, 3)
    with pytest.raises(ValueError):
        geometry.R_P_B(wx, wz, "sideways")


def test_printed_order_covers_a_strip_physical_order_the_whole_field():
    wx, wz = simulation.pose_plan()
    printed = simulation.observe(TABLE2_TRUE_INTRINSICS, TABLE2_TRUE_EXTRINSICS, wx, wz)
    physical = simulation.observe(TABLE2_TRUE_INTRINSICS, PHYSICAL, wx, wz)
    assert len(printed) == 665                        # the paper's simulation (issue 2's "about 665")
    assert _azimuth_spread_deg(printed) <= 60
    assert len(physical) == 955
    assert _azimuth_spread_deg(physical) == 360       # every 10-degree azimuth bin has points


def test_noise_free_recovery_with_physical_order():
    wx, wz = simulation.pose_plan()
    clean = simulation.observe(TABLE2_TRUE_INTRINSICS, PHYSICAL, wx, wz)
    r = calibrate(clean, TABLE2_GUESS, CalibrationOptions(axis_order="physical"))
    assert r.converged
    np.testing.assert_allclose(r.intrinsics.params, TABLE2_TRUE_INTRINSICS.params, rtol=1e-6)
    assert r.mre_px < 1e-6
    assert r.extrinsics.axis_order == "physical"


def test_noisy_physical_order_near_the_statistical_limit():
    rres = []
    for seed in range(6):
        noisy, clean = simulation.simulate(1.0, seed, extrinsics=PHYSICAL)
        r = calibrate(noisy, TABLE2_GUESS, CalibrationOptions(axis_order="physical"))
        assert r.converged
        rres.append(rre_px(clean.uv, predict_uv(r.intrinsics, r.extrinsics, clean)))
    limit = 1.0 * np.sqrt(identifiable_parameters(3, 4) / (2 * len(clean)))
    assert 0.8 * limit < np.mean(rres) < 1.2 * limit


def test_wrong_axis_order_does_not_fit():
    """A config that names the wrong order must show up as a bad fit, not pass silently."""
    noisy, _clean = simulation.simulate(0.1, 1, extrinsics=PHYSICAL)
    r = calibrate(noisy, TABLE2_GUESS, CalibrationOptions(axis_order="printed"))
    # a large MRE, or no finite MRE at all (points the fitted model cannot image) and then
    # converged = False: either way the station's fit limits FAIL it
    assert not r.mre_px <= 1.0
    assert r.converged is False or r.mre_px > 1.0


def test_result_json_round_trips_axis_order(tmp_path):
    d = obsio.extrinsics_to_dict(PHYSICAL)
    assert d["axis_order"] == "physical"
    doc = {"intrinsics": {"u0": 195.0, "v0": 150.0, "k": 1.005, "s": 0.005, "a0": 136.9, "a2": -0.0027,
                          "a3": 2.43e-6, "a4": -1.98e-8, "width": 384, "height": 288},
           "extrinsics": d}
    import json
    _model, ex = obsio.parse_result_json(json.dumps(doc))
    assert ex.axis_order == "physical"
    doc["extrinsics"]["axis_order"] = "diagonal"
    from host.errors import InputError
    with pytest.raises(InputError, match="axis_order"):
        obsio.parse_result_json(json.dumps(doc), path="R.json")


def test_renderer_truth_follows_axis_order():
    from host.frames.render import RenderSettings, render_frame

    wx, wz = 60.0, 130.0
    fr = render_frame(TABLE2_TRUE_INTRINSICS, PHYSICAL, [400, 350, 300], wx, wz, RenderSettings(), seed=1)
    X = PHYSICAL.points_in_camera(np.array([wx]), np.array([wz]))[0]
    uv, _ = TABLE2_TRUE_INTRINSICS.project(X)
    from host.detection.detect import detect

    found = {s.target: (s.u, s.v) for s in detect(fr.pixels, method="default",
                                                   predicted=uv).spots if s.target}
    for k in range(3):
        t = fr.truth_for(k + 1)
        np.testing.assert_allclose(t.uv, uv[k], atol=1e-9)
        if t.observed:                    # the spot is imaged where the physical order puts it
            np.testing.assert_allclose(found[k + 1], uv[k], atol=0.05)
    assert any(fr.truth_for(k + 1).observed for k in range(3))
