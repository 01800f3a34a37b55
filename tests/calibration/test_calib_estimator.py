"""The three-step estimator on the paper's Table 2 simulation (few runs: the 200-run Fig. 8
reproduction is bench/bench_calibration.py)."""
from dataclasses import replace

import numpy as np
import pytest
from scipy.optimize import approx_fprime  # noqa: F401  (scipy is the reference library here)

from host.calibration.estimator import (CalibrationOptions, _Problem, calibrate,
                                        identifiable_parameters, rre_px, select_order)
from host.calibration.models import TABLE2_TRUE_INTRINSICS
from host.calibration.simulation import (TABLE2_GUESS, TABLE2_TRUE_EXTRINSICS, CalibrationGuess,
                                         observe, pose_plan, simulate)
from host.errors import InputError


def test_p_is_22_and_limit_matches_the_paper():
    p = identifiable_parameters(3, 4)
    n = len(simulate(0.0, 0)[1])
    assert (p, n) == (22, 665)
    assert 2.0 * np.sqrt(p / (2 * n)) == pytest.approx(0.2572, abs=1e-4)   # paper: 0.254


@pytest.mark.parametrize("form", ["printed", "correct"])
def test_noise_free_recovery_to_1e_6(form):
    ex = replace(TABLE2_TRUE_EXTRINSICS, offset_form=form)
    _, clean = simulate(0.0, 0, extrinsics=ex)
    res = calibrate(clean, TABLE2_GUESS, CalibrationOptions(offset_form=form))
    assert res.converged
    rel = np.abs(res.intrinsics.params / TABLE2_TRUE_INTRINSICS.params - 1.0)
    assert rel.max() < 1e-6, dict(zip(res.intrinsics.param_names, rel))
    assert res.mre_px < 1e-6
    assert np.allclose(res.extrinsics.targets, ex.targets, atol=1e-6)
    assert np.allclose(res.extrinsics.camera_xyz, ex.camera_xyz, atol=1e-6)
    assert res.extrinsics.alpha_deg == pytest.approx(-2.0, abs=1e-6)
    assert res.extrinsics.phi_deg == pytest.approx(178.0, abs=1e-6)
    # Fig. 10: the cost falls over the iterations and step 3 ends below step 1
    assert res.cost_history_step1[0] > 1e5 * res.cost_history_step1[-1]
    assert res.cost_history_step3[-1] < res.cost_history_step1[-1]
    assert res.iterations == len(res.cost_history) - 2


@pytest.mark.parametrize("kind,form", [("ideal", "printed"), ("poly", "printed"),
                                       ("ideal", "correct"), ("poly", "correct")])
def test_problem_jacobian_matches_finite_differences(kind, form):
    noisy, _ = simulate(1.0, 3)
    prob = _Problem(noisy, 3, form, 10.0, kind, 4, 384, 288)
    ex = replace(TABLE2_TRUE_EXTRINSICS, offset_form=form)
    from host.calibration.models import EquidistantModel
    intr = EquidistantModel(195.0, 150.0, 137.0) if kind == "ideal" else TABLE2_TRUE_INTRINSICS
    x = prob.pack(ex, intr)
    J = prob.jac(x)
    for i in range(len(x)):
        h = 1e-6 * max(1.0, abs(x[i]))
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        num = (prob.fun(xp) - prob.fun(xm)) / (2 * h)
        assert np.max(np.abs(J[:, i] - num)) <= 1e-5 * max(1.0, np.abs(num).max()), i


def test_noisy_runs_reach_the_statistical_limit():
    """Mean RRE of a few sigma = 1 runs is near sigma sqrt(p/2n) (200 runs: see bench)."""
    sigma, rres = 1.0, []
    for seed in range(8):
        noisy, clean = simulate(sigma, seed)
        res = calibrate(noisy)
        assert res.converged
        assert res.mre_px == pytest.approx(sigma, rel=0.1)
        rres.append(rre_px(clean.uv, res.predict(clean)))
    limit = sigma * np.sqrt(22 / (2 * 665))
    assert np.mean(rres) == pytest.approx(limit, rel=0.15)


def test_std_matches_the_spread_of_repeated_runs():
    """The covariance std of u0 agrees with the Monte-Carlo spread within a factor of 2."""
    u0, sd = [], []
    for seed in range(12):
        res = calibrate(simulate(0.5, 100 + seed)[0])
        u0.append(res.intrinsics.u0)
        sd.append(res.std["u0"])
    assert 0.5 < np.std(u0, ddof=1) / np.median(sd) < 2.0
    assert res.std["targets"][0, 2] == 0.0      # B_Z_D1 is fixed


def _with_outliers(sigma, frac, seed):
    noisy, clean = simulate(sigma, seed)
    rng = np.random.default_rng(seed + 1000)
    idx = rng.choice(len(noisy), int(frac * len(noisy)), replace=False)
    uv = noisy.uv.copy()
    uv[idx] += rng.uniform(15, 60, (len(idx), 2)) * rng.choice([-1, 1], (len(idx), 2))
    return noisy.with_uv(uv), clean, idx


def test_robust_loss_finds_outliers_and_beats_plain_least_squares():
    noisy, clean, idx = _with_outliers(0.3, 0.03, 7)
    plain = calibrate(noisy)
    robust = calibrate(noisy, options=CalibrationOptions(robust_loss="soft_l1"))
    assert robust.converged
    found = {o.row for o in robust.outliers}
    assert found == set(idx.tolist())
    assert not robust.inliers[idx].any() and robust.inliers.sum() == len(noisy) - len(idx)
    rre_plain = rre_px(clean.uv, plain.predict(clean))
    rre_robust = rre_px(clean.uv, robust.predict(clean))
    limit = 0.3 * np.sqrt(22 / (2 * (len(noisy) - len(idx))))
    assert rre_robust < 1.5 * limit < rre_plain
    assert robust.outliers[0].target in (1, 2, 3)


def test_robust_loss_without_outliers_matches_plain():
    noisy, clean = simulate(0.5, 11)
    plain = calibrate(noisy)
    robust = calibrate(noisy, options=CalibrationOptions(robust_loss="huber"))
    assert robust.outliers == []
    assert rre_px(clean.uv, robust.predict(clean)) == pytest.approx(
        rre_px(clean.uv, plain.predict(clean)), rel=0.05)


def test_order_selection_by_held_out_poses():
    noisy, clean = simulate(0.1, 5)
    sel = select_order(noisy, options=CalibrationOptions(order_candidates=(2, 3, 4, 5), cv_folds=3))
    cv = dict(zip(sel.orders, sel.cv_rms_px))
    assert sel.chosen in (4, 5)
    assert cv[2] > 1.1 * cv[4] and cv[3] > cv[4]  # too low an order predicts held-out poses worse
    assert cv[4] == pytest.approx(0.1, rel=0.3)  # N = 4 predicts them to the noise
    res = calibrate(noisy, options=CalibrationOptions(select_order=True, order_candidates=(2, 3, 4, 5),
                                                      cv_folds=3))
    assert res.order_selection.chosen == res.intrinsics.order == sel.chosen


def test_finite_difference_jacobian_gives_the_same_solution():
    """Same fit in image space (the parameters may stop at other points of the flat valleys)."""
    noisy, _ = simulate(0.5, 2)
    a = calibrate(noisy)
    b = calibrate(noisy, options=CalibrationOptions(jacobian="2-point"))
    assert b.converged
    assert b.mre_px == pytest.approx(a.mre_px, rel=1e-3)
    assert np.allclose(a.predict(noisy), b.predict(noisy), atol=0.05)
    _, clean = simulate(0.0, 0)
    a = calibrate(clean)
    b = calibrate(clean, options=CalibrationOptions(jacobian="2-point"))
    assert np.allclose(a.intrinsics.params, b.intrinsics.params, rtol=1e-8)


def test_bad_observation_sets_are_input_errors():
    _, clean = simulate(0.0, 0)
    with pytest.raises(InputError, match="too few points"):
        calibrate(clean.subset(np.arange(8)))
    with pytest.raises(InputError, match="target 3 has no observations"):
        calibrate(clean.subset(clean.target_idx0 < 2))
    with pytest.raises(InputError, match="unknown target"):
        calibrate(clean, CalibrationGuess(targets=np.array([[0, 0, 10.0]] * 2)))


def test_degenerate_pose_set_is_an_input_error():
    """Only omega_x = 0 poses: the table turns about the optical axis region only."""
    wx, wz = pose_plan()
    obs = observe(TABLE2_TRUE_INTRINSICS, TABLE2_TRUE_EXTRINSICS, wx, wz)
    one_axis = obs.subset(obs.omega_z_deg == 0.0)
    with pytest.raises(InputError, match="degenerate pose set"):
        calibrate(one_axis)


def test_not_converging_is_reported_not_raised():
    noisy, _ = simulate(1.0, 0)
    res = calibrate(noisy, options=CalibrationOptions(max_nfev=3))
    assert not res.converged
    assert np.isfinite(res.mre_px)


def test_geometry_warnings_flag_collapsed_or_far_geometry():
    from host.calibration.estimator import geometry_warnings

    assert geometry_warnings(TABLE2_TRUE_EXTRINSICS, 10.0) == []
    collapsed = replace(TABLE2_TRUE_EXTRINSICS, targets=np.array([[1, 1, 10.0], [0, 0, 1e-9],
                                                                   [0, 0, 1e-9]]),
                        camera_xyz=np.array([1e-10, 0, 0]))
    w = geometry_warnings(collapsed, 10.0)
    assert len(w) == 2 and "target 2" in w[0] and "target 3" in w[1]
    far = replace(TABLE2_TRUE_EXTRINSICS, camera_xyz=np.array([-5.0, 49.0, 47.0]), alpha_deg=-75.0)
    w = geometry_warnings(far, 10.0)
    assert any("camera offset" in x for x in w) and any("alpha_deg" in x for x in w)
    _, clean = simulate(0.0, 0)
    assert calibrate(clean).warnings == []


@pytest.mark.parametrize("seed", [1000, 1004])
def test_dense_lm_gives_scipy_minpacks_solution_on_noisy_data(seed):
    """Our default solver and scipy's least_squares('lm') (the reference) reach the same least-
    squares solution of noisy Table 2 data when both are run to tight tolerances: the same cost,
    image-space fit, parameters (to the flatness of the valleys) and covariance std."""
    noisy, _ = simulate(1.0, seed)
    tight = dict(ftol=1e-15, xtol=1e-15, gtol=1e-12)
    ours = calibrate(noisy, options=CalibrationOptions(**tight))
    ref = calibrate(noisy, options=CalibrationOptions(method="lm", **tight))
    assert ours.converged and ref.converged
    assert ours.mre_px == pytest.approx(ref.mre_px, rel=1e-12)
    assert np.max(np.abs(ours.predict(noisy) - ref.predict(noisy))) < 1e-5
    assert np.allclose(ours.intrinsics.params, ref.intrinsics.params, rtol=1e-5, atol=0)
    assert np.allclose(ours.extrinsics.targets, ref.extrinsics.targets, atol=1e-5)
    assert np.allclose(ours.extrinsics.camera_xyz, ref.extrinsics.camera_xyz, atol=1e-5)
    for name in ("u0", "v0", "k", "s", "a0", "a2", "a3", "a4", "alpha_deg", "beta_deg", "phi_deg"):
        assert ours.std[name] == pytest.approx(ref.std[name], rel=1e-4), name
    assert np.allclose(ours.std["targets"], ref.std["targets"], rtol=1e-4)
    # at the default tolerances both stop on gtol near that solution
    a = calibrate(noisy)
    b = calibrate(noisy, options=CalibrationOptions(method="lm"))
    assert a.converged and b.converged and "gtol" in a.message
    assert a.mre_px == pytest.approx(ours.mre_px, rel=3e-3)
    assert b.mre_px == pytest.approx(ours.mre_px, rel=3e-3)


def test_std_is_the_covariance_of_the_jacobian_at_the_solution():
    """std = sqrt(diag(s^2 (J^T J)^-1)), J by central differences of the public model API."""
    noisy, _ = simulate(1.0, 1001)
    res = calibrate(noisy)
    prob = _Problem(noisy, 3, "printed", 10.0, "poly", 4, 384, 288)
    x = prob.pack(res.extrinsics, res.intrinsics)
    J = np.empty((2 * len(noisy), len(x)))
    for i in range(len(x)):
        h = 1e-6 * max(1.0, abs(x[i]))
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        J[:, i] = (prob.residual_model_api(xp) - prob.residual_model_api(xm)) / (2 * h)
    r = prob.residual_model_api(x)
    sd = np.sqrt(np.diag(float(r @ r) / (len(r) - len(x)) * np.linalg.inv(J.T @ J)))
    o = 8
    assert res.std["u0"] == pytest.approx(sd[o + 6], rel=1e-4)
    assert res.std["k"] == pytest.approx(sd[o + 8], rel=1e-4)
    assert res.std["phi_deg"] == pytest.approx(np.degrees(sd[o + 2]), rel=1e-4)
    assert res.std["a2"] == pytest.approx(sd[o + 11] * 100.0 ** -1, rel=1e-4)


def test_fused_residual_follows_the_models_first_branch():
    """A polynomial whose theta(rho) has a narrow dip (a degenerate fit met in a Fig. 8 run):
    the first branch ends at the dip (found exactly, not by sampling), and the solver's residual
    and the public model agree on which rays are imaged and where."""
    from host.calibration.estimator import points_in_camera
    from host.calibration.models import ScaramuzzaModel, branch_end

    m = ScaramuzzaModel(233.6, 290.4, 0.811, 0.1427, (1.4349, 0.002472, -2.1032e-05, 2.0644e-08))
    rho = np.arange(0.0, 200.0, 1e-3)
    th = np.arctan2(rho, m.P(rho))
    first_dip = rho[np.argmax(np.diff(th) <= 0)]
    assert branch_end(m.poly_full(), 1920.0) == pytest.approx(first_dip, abs=2e-3)
    assert 1 < first_dip < 100 and th.max() > np.radians(95)    # the second branch goes on
    th_end = np.arctan2(first_dip, m.P(first_dip))
    rays = np.radians([30.0, 60.0])
    rays = np.concatenate([rays, [th_end - 1e-4, th_end + 1e-4, np.radians(100.0)]])
    _, valid = m.project(np.stack([np.sin(rays), 0 * rays, np.cos(rays)], -1))
    assert valid.tolist() == [True, True, True, False, False]
    noisy, _ = simulate(0.5, 1)
    prob = _Problem(noisy, 3, "printed", 10.0, "poly", 4, 384, 288)
    tilted = replace(TABLE2_TRUE_EXTRINSICS, alpha_deg=-30.0)     # field angles 61..94 deg
    x = prob.pack(tilted, m)
    fused, api = prob.residual(x).copy(), prob.residual_model_api(x)
    imaged = m.project(points_in_camera(tilted, noisy))[1][prob.geo.order]
    assert 0 < imaged.sum() < len(imaged)            # some rays fall past the first branch
    assert not prob.all_imaged
    both = np.concatenate([imaged, imaged])
    assert np.allclose(fused[both], api[both], atol=1e-9)


@pytest.mark.parametrize("form", ["printed", "correct"])
@pytest.mark.parametrize("axis", ["printed", "physical"])
def test_mirror_of_the_ideal_model_projects_identically(form, axis):
    from host.calibration.estimator import mirror_ideal, predict_uv
    from host.calibration.models import EquidistantModel

    ex = replace(TABLE2_TRUE_EXTRINSICS, offset_form=form, axis_order=axis, alpha_deg=-7.0,
                 beta_deg=3.0, phi_deg=150.0, camera_xyz=np.array([0.3, -0.5, 1.0]))
    obs = simulate(0.0, 0, extrinsics=ex)[1]
    ideal = EquidistantModel(190.0, 140.0, 135.0, 384, 288)
    twin_ex, twin = mirror_ideal(ex, ideal)
    assert twin.f_px == -135.0 and twin_ex.phi_deg == pytest.approx(-30.0)
    assert np.allclose(predict_uv(ideal, ex, obs), predict_uv(twin, twin_ex, obs), atol=1e-9)
    back_ex, back = mirror_ideal(twin_ex, twin)
    assert back.f_px == 135.0 and back_ex.phi_deg == pytest.approx(150.0)
    assert np.allclose(back_ex.camera_xyz, ex.camera_xyz)


@pytest.mark.parametrize("dphi,remedy", [(100.0, None), (150.0, "mirror"), (-120.0, "restarted")])
def test_grossly_wrong_roll_guess_still_converges(dphi, remedy):
    """A guess with the camera roll phi off by 100-150 deg (and other errors): step 1 lands at
    the mirror solution f < 0 (mapped to its twin) or in a wrong basin (median point error above
    3 px: restarted from phi + 90, - 90, + 180); calibrate reaches the fit from Table 2's guess and says what it
    did in the message."""
    from host.calibration.simulation import CalibrationGuess

    noisy, _ = simulate(0.5, 3)
    ref = calibrate(noisy)
    g = CalibrationGuess(phi_deg=180.0 + dphi, alpha_deg=-10.0, beta_deg=8.0, u0=170.0, v0=160.0,
                         f_mm=2.0)
    res = calibrate(noisy, g)
    assert res.converged and res.intrinsics.a[0] > 0
    assert res.mre_px == pytest.approx(ref.mre_px, rel=2e-3)
    assert ("restarted" in res.message) == (remedy == "restarted")
    assert ("mirror" in res.message) == (remedy == "mirror")
    if remedy == "restarted":         # without the restart it stays in the wrong basin
        plain = calibrate(noisy, g, CalibrationOptions(restart_step1_median_px=None))
        assert plain.mre_px > 10.0
