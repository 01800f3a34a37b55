"""Dense Levenberg-Marquardt on the normal equations, for small parameter counts (pure, no I/O).

Why not scipy.optimize.least_squares: with ~20 parameters and ~1300 residuals, MINPACK's QR of
the full Jacobian at every iteration (and its per-iteration Python/Fortran overhead) costs more
than our whole analytic residual + Jacobian evaluation. The normal matrix J^T J is only P x P:
one BLAS product per Jacobian, then Cholesky factorisations of P x P matrices (microseconds).

The method is MINPACK's (Moré 1978, "The Levenberg-Marquardt algorithm: implementation and
theory"), on the normal equations instead of a QR of J:
    variables scaled by D = Marquardt's diagonal (running maximum of the Jacobian column norms,
    MINPACK's mode 1 / scipy's x_scale='jac');
    trust region |D h| <= delta; the step h(lam) = -(J^T J + lam D^2)^-1 J^T r with lam found by
    Moré's safeguarded Newton iteration on |D h(lam)| = delta (within 10%; lam = 0, the
    Gauss-Newton step, when that lies inside);
    a (damped) normal matrix whose Cholesky pivot falls below 1e-12 of its largest diagonal
    element counts as singular (our rule; MINPACK's QR only skips exact zeros): at a symmetric
    start (Table 2's targets on the Z axis leave one direction unobserved) the Gauss-Newton step
    would be rounding noise, so the damped search takes over, the same in the C and Python
    implementations;
    gain ratio q = actual / predicted reduction; q <= 1/4: shrink delta, q >= 3/4 (or a
    Gauss-Newton step): delta = 2 |D h| (MINPACK's update); accept when q >= 1e-4.
Stopping criteria with MINPACK's semantics (so the estimator's tolerances mean the same thing
with either solver; cost = sum of squared residuals):
    gtol: max_j |J_j . r| / (|J_j| |r|) <= gtol at an iterate (cosine of residual and columns);
    ftol: relative actual and predicted reductions both <= ftol (and q <= 2) for a trial step;
    xtol: delta <= xtol |D x|;
    max_nfev residual evaluations (Jacobian evaluations not counted, as MINPACK's lmder).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg.lapack import dposv, dtrtrs

ACCEPT_RATIO = 1e-4
SINGULAR_PIVOT = 1e-12         # Cholesky pivot^2 / largest diagonal below which J^T J is singular
STEP_BOUND_FACTOR = 100.0      # MINPACK's ``factor``: initial delta = factor |D x0|
LAMBDA_SEARCH_STEPS = 10

MESSAGES = {
    "gtol": "`gtol` termination condition is satisfied.",
    "ftol": "`ftol` termination condition is satisfied.",
    "xtol": "`xtol` termination condition is satisfied.",
    "ftol+xtol": "Both `ftol` and `xtol` termination conditions are satisfied.",
    "zero": "The residuals are zero.",
    "max_nfev": "The maximum number of function evaluations is exceeded.",
    "stalled": "No further reduction is possible (the trust region vanished).",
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


def _solve_damped(As, gs, lam):
    """p = -(As + lam I)^-1 gs by Cholesky; returns (p, lower factor) or (None, None) when the
    matrix is not positive definite or numerically singular (a pivot <= SINGULAR_PIVOT x its
    largest diagonal element)."""
    M = As.copy()
    if lam != 0.0:
        M.flat[:: len(M) + 1] += lam
    dmax = float(M.diagonal().max())
    c, p, info = dposv(M, gs, lower=1, overwrite_a=1)
    if info != 0 or not math.isfinite(p.sum()):
        return None, None
    piv = c.diagonal()
    if float(np.min(piv)) ** 2 <= SINGULAR_PIVOT * dmax:
        return None, None
    p *= -1.0
    return p, c


def _lm_step(As, gs, delta, lam, gauss_newton):
    """Moré's search for lam >= 0 with |p(lam)| ~ delta (scaled variables), given the
    Gauss-Newton step (or None when J^T J is singular). Returns (lam, p)."""
    gnorm = math.sqrt(float(gs @ gs))
    p = gauss_newton
    if p is not None and math.sqrt(float(p @ p)) <= 1.1 * delta:
        return 0.0, p                                    # Gauss-Newton step inside the region
    lo, hi = 0.0, gnorm / delta
    if lam <= 0.0:
        lam = 1e-3 * hi
    best = None
    for _ in range(LAMBDA_SEARCH_STEPS):
        if not lo < lam < hi:
            lam = max(1e-3 * hi, np.sqrt(lo * hi))
        p, c = _solve_damped(As, gs, lam)
        if p is None:                                   # not positive definite: more damping
            lo = lam
            continue
        pn = math.sqrt(float(p @ p))
        best = (lam, p)
        if abs(pn - delta) <= 0.1 * delta:
            break
        if pn > delta:
            lo = max(lo, lam)
        else:
            hi = min(hi, lam)
        q, _info = dtrtrs(c, p, lower=1)
        qn2 = float(q @ q)
        lam = lam + (pn * pn / qn2) * (pn - delta) / delta
    if best is None:
        lam = hi if hi > 0 else 1.0
        for _ in range(64):
            p, _ = _solve_damped(As, gs, lam)
            if p is not None:
                return lam, p
            lam *= 10.0
        # never positive definite (not reached with a finite J^T J): steepest descent to the
        # region's boundary
        return lam, (-gs * (delta / gnorm) if gnorm > 0 else np.zeros_like(gs))
    return best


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
    diag = None
    delta = None
    lam = 0.0
    first = True
    while True:
        if cost == 0.0:
            return LMResult(x, 0.0, "zero", True, nfev, njev, history)
        JT = jacobian_t(x)
        njev += 1
        A = JT @ JT.T
        g = JT @ r
        col = np.sqrt(A.diagonal())
        if not math.isfinite(float(col.sum()) + float(g.sum())):
            return LMResult(x, 0.5 * cost, "nonfinite", False, nfev, njev, history)
        # gtol: cosine between the residual vector and every Jacobian column (MINPACK; columns
        # that are zero do not count)
        if float(col.min()) > 0.0:
            safe = col
        else:
            safe = np.where(col > 0, col, np.inf)
        if float(np.max(np.abs(g) / safe)) <= gtol * math.sqrt(cost):
            return LMResult(x, 0.5 * cost, "gtol", True, nfev, njev, history)
        if diag is None:
            diag = np.where(col > 0, col, 1.0)
        else:
            np.maximum(diag, col, out=diag)
        As = A / diag[:, None]
        As /= diag
        gs = g / diag
        xnorm = float(np.linalg.norm(diag * x))
        if delta is None:
            delta = STEP_BOUND_FACTOR * xnorm if xnorm > 0 else STEP_BOUND_FACTOR
        gauss_newton = _solve_damped(As, gs, 0.0)[0]
        while True:   # trial steps at this iterate until one is accepted or a test is met
            lam, p = _lm_step(As, gs, delta, lam, gauss_newton)
            pnorm = math.sqrt(float(p @ p))
            if first:
                delta = min(delta, pnorm)
                first = False
            x_new = x + p / diag
            r_new = residual(x_new)
            nfev += 1
            cost_new = float(r_new @ r_new)
            # relative reductions as MINPACK (fnorm^2 = cost)
            jh2 = float(p @ (As @ p))                           # |J h|^2
            lp2 = lam * pnorm * pnorm
            prered = (jh2 + 2.0 * lp2) / cost
            dirder = -(jh2 + lp2) / cost
            actred = 1.0 - cost_new / cost if math.isfinite(cost_new) and \
                cost_new < 100.0 * cost else -1.0
            ratio = actred / prered if prered != 0 else 0.0
            if ratio <= 0.25:                                   # MINPACK's radius update
                temp = 0.5 if actred >= 0 else 0.5 * dirder / (dirder + 0.5 * actred)
                if cost_new >= 100.0 * cost or not math.isfinite(cost_new) or temp < 0.1:
                    temp = 0.1
                delta = temp * min(delta, pnorm / 0.1)
                lam = lam / temp
            elif lam == 0.0 or ratio >= 0.75:
                delta = pnorm / 0.5
                lam = 0.5 * lam
            accepted = ratio >= ACCEPT_RATIO
            if accepted:
                x, r, cost = x_new, r_new, cost_new
                history.append(cost)
                xnorm = float(np.linalg.norm(diag * x))
            f_conv = abs(actred) <= ftol and prered <= ftol and 0.5 * ratio <= 1.0
            x_conv = delta <= xtol * xnorm
            if f_conv or x_conv or nfev >= max_nfev or delta <= 1e-300:
                if not accepted:        # leave the residual callback at the returned x
                    r = residual(x)
                if f_conv or x_conv:
                    status = "ftol+xtol" if f_conv and x_conv else ("ftol" if f_conv else "xtol")
                    return LMResult(x, 0.5 * cost, status, True, nfev, njev, history)
                if nfev >= max_nfev:
                    return LMResult(x, 0.5 * cost, "max_nfev", False, nfev, njev, history)
                return LMResult(x, 0.5 * cost, "stalled", True, nfev, njev, history)
            if accepted:
                break
