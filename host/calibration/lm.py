"""Dense Levenberg-Marquardt on the normal equations, for small parameter counts (pure, no I/O).

Why not scipy.optimize.least_squares: with ~20 parameters and ~1300 residuals, MINPACK's QR of
the full Jacobian at every iteration (and its per-iteration Python/Fortran overhead) costs more
than our whole analytic residual + Jacobian evaluation. The normal matrix J^T J is only P x P:
one BLAS product per accepted iterate, then a Cholesky factorisation per trial step.

The method (Marquardt 1963; Nielsen's damping update, Madsen, Nielsen & Tingleff, "Methods for
non-linear least squares problems", 2004, Sec. 3.2):
    solve (J^T J + lam D^2) h = -J^T r, D = Marquardt's diagonal scaling (running maximum of the
    Jacobian column norms, as MINPACK's mode 1 / scipy's x_scale='jac');
    gain ratio q = (actual reduction) / (reduction predicted by the linear model);
    q > 1e-4: accept, lam *= max(1/3, 1 - (2q - 1)^3), nu = 2;  else: lam *= nu, nu *= 2.
Stopping criteria with MINPACK's semantics (so the estimator's tolerances mean the same thing
with either solver; cost = sum of squared residuals):
    gtol: max_j |J_j . r| / (|J_j| |r|) <= gtol at an iterate (cosine of residual and columns);
    ftol: relative actual and predicted reductions both <= ftol (and q <= 2) for a trial step;
    xtol: |D h| <= xtol (|D x| + xtol) for a trial step;
    max_nfev residual evaluations (Jacobian evaluations not counted, as MINPACK's lmder).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg.lapack import dposv

ACCEPT_RATIO = 1e-4
LAMBDA0 = 1e-3
LAMBDA_MAX = 1e16
DECREASE_MIN = 1.0 / 3.0

MESSAGES = {
    "gtol": "`gtol` termination condition is satisfied.",
    "ftol": "`ftol` termination condition is satisfied.",
    "xtol": "`xtol` termination condition is satisfied.",
    "ftol+xtol": "Both `ftol` and `xtol` termination conditions are satisfied.",
    "zero": "The residuals are zero.",
    "max_nfev": "The maximum number of function evaluations is exceeded.",
    "stalled": "No further reduction is possible (damping at its limit).",
    "nonfinite": "The residuals or the Jacobian are not finite at the starting point.",
}


@dataclass
class LMResult:
    """What :func:`levenberg_marquardt` returns (named like scipy's OptimizeResult)."""

    x: np.ndarray
    cost: float                 # 0.5 * sum of squares (scipy's convention)
    status: str                 # a key of MESSAGES
    success: bool
    nfev: int
    njev: int
    cost_history: list = field(default_factory=list)   # sum of squares at every accepted iterate

    @property
    def message(self) -> str:
        return MESSAGES[self.status]


def levenberg_marquardt(residual, jacobian_t, x0, ftol=1e-12, xtol=1e-12, gtol=1e-8,
                        max_nfev=1000) -> LMResult:
    """Minimise |residual(x)|^2.

    ``residual(x)`` -> r (m,); ``jacobian_t(x)`` -> J^T (P, m) at the x of the latest
    ``residual`` call it is given (the caller may reuse that call's intermediate products).
    Neither result is modified here, so they may be internal buffers."""
    x = np.array(x0, float)
    r = residual(x)
    nfev, njev = 1, 0
    cost = float(r @ r)
    if not np.isfinite(cost):
        return LMResult(x, 0.5 * cost, "nonfinite", False, nfev, njev, [cost])
    history = [cost]
    lam, nu = LAMBDA0, 2.0
    diag = None
    while True:
        if cost == 0.0:
            return LMResult(x, 0.0, "zero", True, nfev, njev, history)
        JT = jacobian_t(x)
        njev += 1
        A = JT @ JT.T
        g = JT @ r
        col = np.sqrt(np.diag(A))
        if not np.isfinite(col.sum() + g.sum()):
            return LMResult(x, 0.5 * cost, "nonfinite", False, nfev, njev, history)
        # gtol: cosine between the residual vector and every Jacobian column (MINPACK; columns
        # that are zero do not count)
        safe = np.where(col > 0, col, np.inf)
        if float(np.max(np.abs(g) / safe)) <= gtol * np.sqrt(cost):
            return LMResult(x, 0.5 * cost, "gtol", True, nfev, njev, history)
        diag = np.where(col > 0, col, 1.0) if diag is None else np.maximum(diag, col)
        d2 = diag * diag
        mg = -g
        xnorm = float(np.linalg.norm(diag * x))
        while True:   # trial steps at this iterate until one is accepted or a test is met
            M = A.copy()
            M.flat[:: len(M) + 1] += lam * d2
            _chol, h, info = dposv(M, mg, lower=1)        # Cholesky solve (LAPACK)
            if info != 0 or not np.isfinite(h.sum()):
                lam, nu = lam * nu, nu * 2.0
                if lam > LAMBDA_MAX:
                    return LMResult(x, 0.5 * cost, "stalled", True, nfev, njev, history)
                continue
            x_new = x + h
            r_new = residual(x_new)
            nfev += 1
            cost_new = float(r_new @ r_new)
            Dh2 = float(h @ (d2 * h))
            predicted = float(h @ (A @ h)) + 2.0 * lam * Dh2      # = -2 g.h - h.A.h >= 0
            actual = cost - cost_new if np.isfinite(cost_new) else -np.inf
            q = actual / predicted if predicted > 0 else -np.inf
            f_conv = (abs(actual) <= ftol * cost and predicted <= ftol * cost and q <= 2.0)
            x_conv = np.sqrt(Dh2) <= xtol * (xnorm + xtol)
            accepted = q > ACCEPT_RATIO
            if accepted:
                x, r, cost = x_new, r_new, cost_new
                history.append(cost)
                lam *= max(DECREASE_MIN, 1.0 - (2.0 * q - 1.0) ** 3)
                nu = 2.0
            else:
                lam, nu = lam * nu, nu * 2.0
            if f_conv or x_conv:
                if not accepted:       # leave the residual callback at the returned x
                    r = residual(x)
                    nfev += 1
                status = "ftol+xtol" if f_conv and x_conv else ("ftol" if f_conv else "xtol")
                return LMResult(x, 0.5 * cost, status, True, nfev, njev, history)
            if nfev >= max_nfev:
                if not accepted:
                    r = residual(x)
                return LMResult(x, 0.5 * cost, "max_nfev", False, nfev, njev, history)
            if lam > LAMBDA_MAX:
                if not accepted:
                    r = residual(x)
                return LMResult(x, 0.5 * cost, "stalled", True, nfev, njev, history)
            if accepted:
                break
