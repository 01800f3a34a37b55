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
