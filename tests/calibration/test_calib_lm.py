"""The dense Levenberg-Marquardt solver (host.calibration.lm) against scipy's MINPACK 'lm' on
small standard problems, and its stopping criteria's semantics."""
import numpy as np
import pytest
from scipy.optimize import least_squares

from host.calibration.lm import levenberg_marquardt


def _exp_fit():
    """y = a exp(-b t) + c sin(d t) with noise: a smooth, well-posed 4-parameter fit."""
    rng = np.random.default_rng(3)
    t = np.linspace(0.0, 6.0, 80)
    truth = np.array([2.5, 0.7, 0.4, 2.1])
    y = truth[0] * np.exp(-truth[1] * t) + truth[2] * np.sin(truth[3] * t) + rng.normal(0, 0.02, t.size)

    def residual(p):
        return p[0] * np.exp(-p[1] * t) + p[2] * np.sin(p[3] * t) - y

    def jac(p):
        e = np.exp(-p[1] * t)
        return np.stack([e, -p[0] * t * e, np.sin(p[3] * t), p[2] * t * np.cos(p[3] * t)], 1)

    return residual, jac, np.array([1.0, 1.0, 0.2, 2.0]), truth


def _rosenbrock():
    def residual(p):
        return np.array([10.0 * (p[1] - p[0] ** 2), 1.0 - p[0]])

    def jac(p):
        return np.array([[-20.0 * p[0], 10.0], [-1.0, 0.0]])

    return residual, jac, np.array([-1.2, 1.0]), np.array([1.0, 1.0])


@pytest.mark.parametrize("problem", [_exp_fit, _rosenbrock])
def test_same_minimum_as_minpack(problem):
    residual, jac, x0, truth = problem()
    ours = levenberg_marquardt(residual, lambda x: jac(x).T, x0, ftol=1e-15, xtol=1e-15, gtol=1e-15)
    ref = least_squares(residual, x0, jac=jac, method="lm", x_scale="jac", ftol=1e-15, xtol=1e-15,
                        gtol=1e-15)
    assert ours.success and ref.success
    assert np.allclose(ours.x, ref.x, rtol=1e-9, atol=1e-12)
    assert ours.cost == pytest.approx(ref.cost, rel=1e-9, abs=1e-20)
    assert np.allclose(ours.x, truth, atol=0.05)
    # the cost falls at every accepted iterate
    assert all(b < a for a, b in zip(ours.cost_history, ours.cost_history[1:]))
    assert ours.cost_history[-1] == pytest.approx(2 * ours.cost)


def test_gtol_is_minpacks_cosine_test():
    """Stopping on gtol means max_j |J_j . r| / (|J_j| |r|) <= gtol at the returned x."""
    residual, jac, x0, _ = _exp_fit()
    for gtol in (1e-2, 1e-4):
        res = levenberg_marquardt(residual, lambda x: jac(x).T, x0, ftol=0, xtol=0, gtol=gtol)
        assert res.status == "gtol" and res.success
        r, J = residual(res.x), jac(res.x)
        cos = np.abs(J.T @ r) / (np.linalg.norm(J, axis=0) * np.linalg.norm(r))
        assert cos.max() <= gtol
    loose = levenberg_marquardt(residual, lambda x: jac(x).T, x0, ftol=0, xtol=0, gtol=1e-2)
    tight = levenberg_marquardt(residual, lambda x: jac(x).T, x0, ftol=0, xtol=0, gtol=1e-4)
    assert loose.nfev < tight.nfev and tight.cost <= loose.cost


def test_zero_residual_xtol_and_max_nfev():
    residual, jac, x0, _ = _rosenbrock()
    res = levenberg_marquardt(residual, lambda x: jac(x).T, x0, ftol=0, xtol=1e-12, gtol=0)
    assert res.success and res.status in ("xtol", "zero", "ftol+xtol")
    assert np.allclose(res.x, 1.0, atol=1e-10)
    short = levenberg_marquardt(residual, lambda x: jac(x).T, x0, max_nfev=3, gtol=0)
    assert not short.success and short.status == "max_nfev" and short.nfev == 3
    assert "maximum number of function evaluations" in short.message


def test_nonfinite_start_is_reported():
    res = levenberg_marquardt(lambda x: np.array([np.nan, 1.0]), lambda x: np.ones((1, 2)),
                              np.array([0.0]))
    assert not res.success and res.status == "nonfinite"
