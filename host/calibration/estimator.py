"""The paper's three-step estimator (Section 3.2) with analytic Jacobians (pure, no I/O).

Step 1: Levenberg-Marquardt on the ideal equidistant model (Eq. 16's parameters).
Step 2: linear fit of a0, a2..aN to rho / tan(theta) = P(rho) with rho = f theta (Eq. 17).
Step 3: Levenberg-Marquardt on the polynomial model over Eq. 19's parameters (k = 1, s = 0 start).

B_Z_D1 is fixed (default 10) to fix the scale. Residuals are (u_hat - u, v_hat - v) per point; the
cost J of Eq. 15 is their sum of squares. Jacobians are analytic: the camera model's d uv/dX and
d uv/d intrinsics (implicit function theorem for the polynomial root) chained with d X_C/d extrinsics
of Eq. 3. scipy.optimize.least_squares does the solving ('lm' = MINPACK for plain least squares,
'trf' with a robust loss when one is asked for).

Beyond the paper: an optional robust loss with an outlier report (outliers are then dropped and the
inliers re-solved by plain least squares), and model-order selection of N by held-out poses
(:func:`select_order`).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.optimize import least_squares

from host.calibration.geometry import OFFSET_FORMS, R_C_P, R_P_B
from host.calibration.models import EquidistantModel, ScaramuzzaModel
from host.calibration.simulation import CalibrationGuess, Extrinsics, Observations
from host.errors import InputError

RHO_SCALE_PX = 100.0   # internal scaling of the polynomial coefficients: b_i = a_i * R^(i-1)
ROBUST_LOSSES = ("soft_l1", "huber", "cauchy", "arctan")


@dataclass(frozen=True)
class CalibrationOptions:
    """How to calibrate. ``order`` is N of Eq. 11 (a0, a2..aN); ``fixed_z1`` the value of B_Z_D1;
    ``jacobian`` "analytic" or a scipy finite-difference scheme ("2-point", for comparison);
    ``method`` scipy's "lm" (MINPACK, default) or "trf" for plain least squares (a robust loss
    always uses "trf");
    ``robust_loss`` one of ROBUST_LOSSES or None (plain least squares, the paper's);
    ``robust_scale_px`` the loss's soft threshold in step 3 (step 1: ``robust_scale_step1_px``,
    larger because the ideal model does not fit exactly); points whose residual exceeds
    ``outlier_sigma`` robust standard deviations (1.4826 MAD) are reported as outliers and,
    with ``refit_inliers``, dropped before a final plain least-squares solve.
    ``select_order``: choose N by held-out poses among ``order_candidates`` (see select_order).
    Tolerances are MINPACK's: ``gtol`` bounds the cosine between the residual vector and every
    Jacobian column. 3e-4 is ~90x below the 1/sqrt(2n) of a random direction: it stops once the
    remaining gain along any parameter is ~1e-7 of the cost, far below the noise, instead of
    crawling along the long, nearly flat valleys of the target distances / camera offset
    (noise-free data never meet it: they stop on ``xtol`` at machine precision)."""

    order: int = 4
    offset_form: str = "printed"
    fixed_z1: float = 10.0
    jacobian: str = "analytic"
    method: str = "lm"
    robust_loss: str | None = None
    robust_scale_px: float = 1.0
    robust_scale_step1_px: float = 10.0
    outlier_sigma: float = 5.0
    refit_inliers: bool = True
    select_order: bool = False
    order_candidates: tuple = (2, 3, 4, 5, 6)
    cv_folds: int = 5
    ftol: float = 1e-12
    xtol: float = 1e-12
    gtol: float = 3e-4
    max_nfev: int = 5000


@dataclass
class Outlier:
    """A point rejected by the robust solve: its row, pose, 1-based target and residual."""

    row: int
    pose: int
    target: int
    residual_px: float


@dataclass
class OrderSelection:
    """Held-out-pose cross-validation of N: RMS prediction error (px) per candidate order."""

    orders: list
    cv_rms_px: list
    chosen: int


@dataclass
class CalibrationResult:
    """What the estimator produced. ``residuals_px`` (n, 2) = model - measured for every input row
    (outliers included); ``inliers`` marks the rows used in the final solve; ``std`` the standard
    deviations from the covariance s^2 (J^T J)^-1 at the solution, by parameter name (degrees for
    angles; ``targets``/``camera_xyz`` as arrays, 0 for the fixed B_Z_D1). ``warnings`` flags
    extrinsics that the cost's flat valleys carried to implausible places (see
    :func:`geometry_warnings`): the image-space fit is still valid, the geometry is not."""

    intrinsics: ScaramuzzaModel
    extrinsics: Extrinsics
    preliminary_intrinsics: EquidistantModel
    preliminary_extrinsics: Extrinsics
    std: dict
    mre_px: float
    n_points: int
    residuals_px: np.ndarray
    inliers: np.ndarray
    cost_history: list
    cost_history_step1: list
    cost_history_step3: list
    converged: bool
    iterations: int
    message: str
    outliers: list = field(default_factory=list)
    order_selection: OrderSelection | None = None
    warnings: list = field(default_factory=list)

    def predict(self, observations: Observations, preliminary: bool = False) -> np.ndarray:
        """Model pixels (n, 2) at the poses/targets of ``observations`` (NaN where not imaged)."""
        intr = self.preliminary_intrinsics if preliminary else self.intrinsics
        extr = self.preliminary_extrinsics if preliminary else self.extrinsics
        return predict_uv(intr, extr, observations)


def predict_uv(intrinsics, extrinsics: Extrinsics, observations: Observations) -> np.ndarray:
    """Pixels of each observation row's target at its pose through a model (n, 2)."""
    Xc = points_in_camera(extrinsics, observations)
    return intrinsics.project(Xc)[0]


def rre_px(uv_true, uv_est) -> float:
    """Eq. 20/21: sqrt(sum ||uv_true - uv_est||^2 / (2 n))."""
    d = np.asarray(uv_true, float) - np.asarray(uv_est, float)
    return float(np.sqrt(np.sum(d * d) / d.size))


def identifiable_parameters(n_targets: int, order: int) -> int:
    """p = 3K (targets) + 3 (angles) + 3 (offset) + 2 (u0, v0) + 2 (k, s) + N - 1 (B_Z_D1 fixed)."""
    return 3 * n_targets + 3 + 3 + 2 + 2 + order - 1


def points_in_camera(ex: Extrinsics, obs: Observations):
    """Eq. 3 for every observation row: (n, 3) target positions in the camera frame."""
    return _points_in_camera_rpb(ex, R_P_B(obs.omega_x_deg, obs.omega_z_deg), obs.target_idx0)


_points_in_camera = points_in_camera     # the name other areas used first


def _points_in_camera_rpb(ex: Extrinsics, Rpb, target_idx0):
    """Eq. 3 for rows with table rotations ``Rpb`` (n,3,3) and 0-based target indices."""
    Rcp = R_C_P(ex.alpha_deg, ex.beta_deg, ex.phi_deg)
    X_P = np.matmul(Rpb, np.asarray(ex.targets, float)[target_idx0][:, :, None])[:, :, 0]
    t = np.asarray(ex.camera_xyz, float)
    return (X_P - t) @ Rcp.T if ex.offset_form == "correct" else X_P @ Rcp.T - t


def _rot(axis, w):
    """R(axis, w) of Eqs. 4-5 for a scalar angle (radians); faster than geometry's array form."""
    c, s = np.cos(w), np.sin(w)
    if axis == "x":
        return np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])
    if axis == "y":
        return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def _drot(axis, w):
    """d R(axis, w) / dw for the printed matrices of Eqs. 4-5."""
    c, s = np.cos(w), np.sin(w)
    if axis == "x":
        return np.array([[0, 0, 0], [0, -s, c], [0, -c, -s]])
    if axis == "y":
        return np.array([[-s, 0, -c], [0, 0, 0], [c, 0, -s]])
    return np.array([[-s, c, 0], [-c, -s, 0], [0, 0, 0]])


class _Problem:
    """Residuals and analytic Jacobian of one step over the shared parameter layout:
    [targets (3K without B_Z_D1), alpha, beta, phi (rad), offset (3), intrinsics...]."""

    def __init__(self, obs: Observations, n_targets: int, offset_form: str, z1: float,
                 kind: str, order: int, width: int, height: int):
        self.obs, self.K, self.form, self.z1 = obs, n_targets, offset_form, z1
        self.kind, self.order, self.width, self.height = kind, order, width, height
        self.n = len(obs)
        self.Rpb = R_P_B(obs.omega_x_deg, obs.omega_z_deg)                  # (n,3,3)
        self.tgt = np.asarray(obs.target_idx0, int)
        self.uv_obs = np.asarray(obs.uv, float)
        self.n_ext = 3 * n_targets - 1 + 6
        self.n_int = 3 if kind == "ideal" else 4 + order
        self.nx = self.n_ext + self.n_int
        self._free_cols = np.delete(np.arange(3 * n_targets), 2)           # drop B_Z_D1
        self._rows = np.arange(self.n)
        self._cache_x = None
        self._pscale = RHO_SCALE_PX ** np.array([1.0] + [1.0 - i for i in range(2, order + 1)])  # da/db
        self.jac_costs: list = []

    # -- packing
    def pack(self, ex: Extrinsics, intr) -> np.ndarray:
        tg = np.asarray(ex.targets, float).ravel()[self._free_cols]
        ang = np.radians([ex.alpha_deg, ex.beta_deg, ex.phi_deg])
        if self.kind == "ideal":
            ip = [intr.u0, intr.v0, intr.f_px]
        else:
            ip = [intr.u0, intr.v0, intr.k, intr.s, *(np.asarray(intr.a, float) / self._pscale)]
        return np.concatenate([tg, ang, np.asarray(ex.camera_xyz, float), ip])

    def unpack(self, x):
        tg = np.empty(3 * self.K)
        tg[self._free_cols] = x[: 3 * self.K - 1]
        tg[2] = self.z1
        o = 3 * self.K - 1
        ang = np.degrees(x[o:o + 3])
        ex = Extrinsics(tg.reshape(self.K, 3), x[o + 3:o + 6].copy(), float(ang[0]), float(ang[1]),
                        float(ang[2]), self.form)
        ip = x[self.n_ext:]
        if self.kind == "ideal":
            intr = EquidistantModel(float(ip[0]), float(ip[1]), float(ip[2]), self.width, self.height)
        else:
            a = tuple(float(v) for v in ip[4:] * self._pscale)
            intr = ScaramuzzaModel(float(ip[0]), float(ip[1]), float(ip[2]), float(ip[3]), a,
                                   self.width, self.height)
        return ex, intr

    # -- evaluation
    def residual_only(self, x):
        """Residuals without the Jacobian (for scipy's finite-difference comparison)."""
        ex, intr = self.unpack(x)
        Xc = _points_in_camera_rpb(ex, self.Rpb, self.tgt)
        if self.kind == "ideal":
            uv = intr.project(Xc)[0]
        else:
            uv = intr.project_jac(Xc, jac=False, clamp=True)[0]
        uv = np.where(np.isfinite(uv), uv, np.array([intr.u0, intr.v0]) + 1e3)
        return (uv - self.uv_obs).ravel()

    def evaluate(self, x):
        if self._cache_x is not None and np.array_equal(x, self._cache_x):
            return self._cache
        o = 3 * self.K - 1
        al, be, ph = x[o:o + 3]
        t = x[o + 3:o + 6]
        Ry, Rx, Rz = _rot("y", be), _rot("x", al), _rot("z", ph)
        Rcp = Ry @ Rx @ Rz
        tg = np.empty(3 * self.K)
        tg[self._free_cols] = x[:o]
        tg[2] = self.z1
        X_D = tg.reshape(self.K, 3)[self.tgt]
        X_P = np.einsum("nij,nj->ni", self.Rpb, X_D)
        Y = X_P - t if self.form == "correct" else X_P
        Xc = Y @ Rcp.T
        if self.form == "printed":
            Xc = Xc - t
        ex, intr = self.unpack(x)
        if self.kind == "ideal":
            uv, valid, J_X, J_p = intr.project_jac(Xc)
        else:
            uv, valid, J_X, J_p = intr.project_jac(Xc, clamp=True)
            J_p[:, :, 4:] *= self._pscale
        bad = ~np.isfinite(uv).all(-1)
        if bad.any():   # keep residuals finite (never happens near a solution)
            uv[bad] = np.array([intr.u0, intr.v0]) + 1e3
            J_X[bad] = 0.0
            J_p[bad] = 0.0
        # d uv / d extrinsics: targets (J_X Rcp Rpb into each row's own target columns),
        # angles (J_X dR Y), offset (-J_X or -J_X Rcp)
        J = np.empty((self.n, 2, self.nx))
        J_t = np.matmul(J_X @ Rcp, self.Rpb)                                    # (n,2,3)
        full = np.zeros((self.n, 2, self.K, 3))
        full[self._rows, :, self.tgt, :] = J_t
        J[:, :, :o] = full.reshape(self.n, 2, 3 * self.K)[:, :, self._free_cols]
        dX = np.empty((self.n, 3, 3))
        for a, dR in enumerate((Ry @ _drot("x", al) @ Rz, _drot("y", be) @ Rx @ Rz,
                                Ry @ Rx @ _drot("z", ph))):
            dX[:, :, a] = Y @ dR.T
        J[:, :, o:o + 3] = np.matmul(J_X, dX)
        J[:, :, o + 3:o + 6] = -(J_X if self.form == "printed" else J_X @ Rcp)
        J[:, :, self.n_ext:] = J_p
        r = (uv - self.uv_obs).ravel()
        self._cache_x, self._cache = x.copy(), (r, J.reshape(2 * self.n, self.nx), Xc, uv)
        return self._cache

    def fun(self, x):
        return self.evaluate(x)[0].copy()      # copies: MINPACK works on its arrays in place

    def jac(self, x):
        r, J = self.evaluate(x)[:2]
        self.jac_costs.append(float(r @ r))
        return J.copy()


def _solve(prob: _Problem, x0, opt: CalibrationOptions, loss=None, f_scale=1.0):
    prob.jac_costs = []
    analytic = opt.jacobian == "analytic"
    jac = prob.jac if analytic else opt.jacobian
    fun = prob.fun if analytic else prob.residual_only
    # max_nfev counts Jacobian evaluations too for finite differences: scale it alike
    nfev = opt.max_nfev if analytic else opt.max_nfev * (prob.nx + 1)
    if loss is None and opt.method == "lm":
        res = least_squares(fun, x0, jac=jac, method="lm", x_scale="jac", ftol=opt.ftol,
                            xtol=opt.xtol, gtol=opt.gtol, max_nfev=nfev)
    else:   # trf's gtol is on the scaled gradient norm, not a cosine: keep it tight
        res = least_squares(fun, x0, jac=jac, method="trf", x_scale="jac",
                            loss="linear" if loss is None else loss, f_scale=f_scale,
                            ftol=opt.ftol, xtol=opt.xtol, gtol=1e-10, max_nfev=nfev)
    r = prob.fun(res.x)
    history = list(prob.jac_costs) + [float(r @ r)]
    if opt.jacobian != "analytic":
        history = [float(2 * res.cost)]
    return res, history


def step2_polynomial(f_px: float, order: int, theta_min_rad: float, theta_max_rad: float,
                     n_samples: int = 200) -> tuple:
    """Eq. 17: fit rho / tan(theta) = a0 + a2 rho^2 + .. + aN rho^N with rho = f theta over the
    observed field angles. Returns (a0, a2, .., aN)."""
    th = np.linspace(max(theta_min_rad, np.radians(1.0)), min(theta_max_rad, np.radians(89.9)),
                     n_samples)
    rho = f_px * th
    y = rho / np.tan(th)
    powers = [0] + list(range(2, order + 1))
    A = np.stack([(rho / RHO_SCALE_PX) ** p for p in powers], -1)
    coef = np.linalg.lstsq(A, y, rcond=None)[0]
    return tuple(float(c / RHO_SCALE_PX ** p) for c, p in zip(coef, powers))


def check_observations(obs: Observations, n_targets: int, order: int) -> None:
    """Raise InputError when the observations cannot determine the parameters."""
    n = len(obs)
    p = identifiable_parameters(n_targets, order)
    if n == 0:
        raise InputError("no observations", field="rows", value=0)
    if np.any(obs.target_idx0 < 0) or np.any(obs.target_idx0 >= n_targets):
        bad = int(obs.target_idx0[(obs.target_idx0 < 0) | (obs.target_idx0 >= n_targets)][0]) + 1
        raise InputError(f"unknown target id (the guess has {n_targets} targets)", field="target",
                         value=bad)
    if 2 * n < p + 1:
        raise InputError(f"too few points for the {p} parameters (need at least {p // 2 + 1})",
                         field="rows", value=n)
    n_poses = len(np.unique(obs.pose))
    if n_poses < 3:
        raise InputError("too few poses (need at least 3)", field="pose", value=n_poses)
    for j in range(n_targets):
        if not np.any(obs.target_idx0 == j):
            raise InputError(f"target {j + 1} has no observations", field="target", value=j + 1)


def _check_rank(prob: _Problem, x, what: str):
    J = prob.jac(x)
    prob.jac_costs = []
    norms = np.linalg.norm(J, axis=0)
    if np.any(norms == 0) or not np.all(np.isfinite(J)):
        raise InputError(f"degenerate pose set: some parameters are not observed ({what})",
                         field="pose", value=len(np.unique(prob.obs.pose)))
    ev = np.linalg.eigvalsh((J / norms).T @ (J / norms))
    sv = np.sqrt(np.clip(ev[::-1], 0.0, None))
    if sv[-1] < 1e-9 * sv[0]:
        raise InputError(f"degenerate pose set: the parameters are not determined ({what}, "
                         f"condition {sv[0] / max(sv[-1], 1e-300):.1e})", field="pose",
                         value=len(np.unique(prob.obs.pose)))


def _generic_point(prob: _Problem, x):
    """A deterministic perturbation of the guess: the rank test there finds structural
    degeneracies of the pose set, not the special symmetry of a guess (targets on the axis)."""
    rng = np.random.default_rng(12345)
    xg = x.copy()
    o = 3 * prob.K - 1
    xg[:o] += rng.uniform(-0.5, 0.5, o)
    xg[o:o + 3] += np.radians(rng.uniform(-2, 2, 3))
    xg[o + 3:o + 6] += rng.uniform(-0.2, 0.2, 3)
    return xg


def _std(prob: _Problem, x, r, J):
    """Standard deviations by name from s^2 (J^T J)^-1 (angles in degrees, a_i unscaled)."""
    m, nx = J.shape
    s2 = float(r @ r) / max(m - nx, 1)
    try:
        cov = s2 * np.linalg.pinv(J.T @ J)
        sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    except np.linalg.LinAlgError:
        sd = np.full(nx, np.nan)
    K, o = prob.K, 3 * prob.K - 1
    tg = np.zeros(3 * K)
    tg[prob._free_cols] = sd[:o]
    ang = np.degrees(sd[o:o + 3])
    ip = sd[prob.n_ext:]
    out = {"u0": ip[0], "v0": ip[1], "k": ip[2], "s": ip[3]}
    a = ip[4:] * prob._pscale
    for name, v in zip(["a0"] + [f"a{i}" for i in range(2, prob.order + 1)], a):
        out[name] = float(v)
    out.update({"alpha_deg": float(ang[0]), "beta_deg": float(ang[1]), "phi_deg": float(ang[2]),
                "camera_xyz": sd[o + 3:o + 6].copy(), "targets": tg.reshape(K, 3)})
    for kname in ("u0", "v0", "k", "s"):
        out[kname] = float(out[kname])
    return out


def geometry_warnings(ex: Extrinsics, fixed_z1: float) -> list:
    """Plausibility of estimated extrinsics: targets that shrank towards the rotation centre,
    a camera offset comparable to the target distances, or a mount tilted by more than 30 deg
    from the guess' frame correspondence (alpha, beta near 0)."""
    out = []
    dist = np.linalg.norm(np.asarray(ex.targets, float), axis=1)
    for j, d in enumerate(dist):
        if d < 0.1 * abs(fixed_z1):
            out.append(f"target {j + 1} estimated {d:.3g} from the rotation centre (weakly "
                       f"determined target distance)")
    t = float(np.linalg.norm(ex.camera_xyz))
    if t > 0.5 * float(dist.max()):
        out.append(f"camera offset {t:.3g} is comparable to the target distances "
                   f"({dist.max():.3g}): implausible geometry")
    for name in ("alpha_deg", "beta_deg"):
        v = float(getattr(ex, name))
        if abs(v) > 30.0:
            out.append(f"{name} = {v:.1f} deg: mount tilt far from the expected frames")
    return out


def _robust_outliers(res_px: np.ndarray, threshold_sigma: float):
    comp = res_px.ravel()
    sigma = 1.4826 * np.median(np.abs(comp - np.median(comp)))
    norm = np.linalg.norm(res_px, axis=1)
    return norm > threshold_sigma * max(sigma, 1e-12), sigma


def calibrate(observations: Observations, guess: CalibrationGuess | None = None,
              options: CalibrationOptions | None = None) -> CalibrationResult:
    """The three-step calibration of ``observations`` from ``guess`` (default: Table 2's guesses).

    Raises InputError for observations that cannot determine the parameters (too few points or
    poses, unknown targets, a degenerate pose set). A solve that does not converge still returns
    its result with ``converged=False``."""
    guess = CalibrationGuess() if guess is None else guess
    opt = CalibrationOptions() if options is None else options
    if opt.offset_form not in OFFSET_FORMS:
        raise InputError(f"must be one of {OFFSET_FORMS}", field="offset_form", value=opt.offset_form)
    if opt.robust_loss is not None and opt.robust_loss not in ROBUST_LOSSES:
        raise InputError(f"must be one of {ROBUST_LOSSES}", field="robust_loss", value=opt.robust_loss)
    if opt.method not in ("lm", "trf"):
        raise InputError("must be 'lm' or 'trf'", field="method", value=opt.method)
    if opt.order < 2:
        raise InputError("polynomial order N must be >= 2", field="order", value=opt.order)
    targets0 = np.asarray(guess.targets, float)
    K = len(targets0)
    check_observations(observations, K, opt.order)
    selection = None
    if opt.select_order:
        selection = select_order(observations, guess, opt)
        opt = replace(opt, order=selection.chosen, select_order=False)

    targets0 = targets0.copy()
    targets0[0, 2] = opt.fixed_z1
    ex0 = Extrinsics(targets0, np.asarray(guess.camera_xyz, float), float(guess.alpha_deg),
                     float(guess.beta_deg), float(guess.phi_deg), opt.offset_form)
    W, H = int(guess.width), int(guess.height)

    # step 1: ideal model
    p1 = _Problem(observations, K, opt.offset_form, opt.fixed_z1, "ideal", opt.order, W, H)
    x1 = p1.pack(ex0, EquidistantModel(guess.u0, guess.v0, guess.f_px, W, H))
    _check_rank(p1, _generic_point(p1, x1), "step 1")
    loss = opt.robust_loss
    res1, hist1 = _solve(p1, x1, opt, loss, opt.robust_scale_step1_px)
    ex1, ideal = p1.unpack(res1.x)

    # step 2: polynomial from the ideal model over the observed field
    Xc1 = p1.evaluate(res1.x)[2]
    th = np.arctan2(np.hypot(Xc1[:, 0], Xc1[:, 1]), Xc1[:, 2])
    a_init = step2_polynomial(ideal.f_px, opt.order, float(th.min()), float(th.max()))

    # step 3: full model
    def step3(obs, ex_start, intr_start):
        p3 = _Problem(obs, K, opt.offset_form, opt.fixed_z1, "poly", opt.order, W, H)
        x3 = p3.pack(ex_start, intr_start)
        return p3, x3

    intr0 = ScaramuzzaModel(ideal.u0, ideal.v0, 1.0, 0.0, a_init, W, H)
    p3, x3 = step3(observations, ex1, intr0)
    res3, hist3 = _solve(p3, x3, opt, loss, opt.robust_scale_px)
    converged = bool(res1.success and res3.success)
    iterations = len(hist1) + len(hist3) - 2
    message = f"step 1: {res1.message} step 3: {res3.message}"
    inliers = np.ones(len(observations), bool)
    outliers = []
    if loss is not None:
        r_px = p3.fun(res3.x).reshape(-1, 2)
        out_mask, _sigma = _robust_outliers(r_px, opt.outlier_sigma)
        norms = np.linalg.norm(r_px, axis=1)
        for i in np.flatnonzero(out_mask):
            outliers.append(Outlier(int(i), int(observations.pose[i]),
                                    int(observations.target_idx0[i]) + 1, float(norms[i])))
        if opt.refit_inliers:
            inliers = ~out_mask
            ex_r, intr_r = p3.unpack(res3.x)
            sub = observations.subset(inliers)
            check_observations(sub, K, opt.order)
            p3, x3 = step3(sub, ex_r, intr_r)
            res3b, hist3b = _solve(p3, x3, opt)
            hist3 = hist3 + hist3b
            res3 = res3b
            converged = converged and bool(res3b.success)
            iterations += len(hist3b) - 1
            message += f" inlier refit: {res3b.message}"

    ex3, intr3 = p3.unpack(res3.x)
    r3, J3 = p3.evaluate(res3.x)[:2]
    std = _std(p3, res3.x, r3, J3)
    all_res = predict_uv(intr3, ex3, observations) - observations.uv
    used = all_res[inliers]
    mre = rre_px(np.zeros_like(used), used)
    if not np.isfinite(mre):
        converged = False
    return CalibrationResult(
        intrinsics=intr3, extrinsics=ex3, preliminary_intrinsics=ideal, preliminary_extrinsics=ex1,
        std=std, mre_px=mre, n_points=int(inliers.sum()), residuals_px=all_res, inliers=inliers,
        cost_history=hist1 + hist3, cost_history_step1=hist1, cost_history_step3=hist3,
        converged=converged, iterations=int(iterations), message=message, outliers=outliers,
        order_selection=selection, warnings=geometry_warnings(ex3, opt.fixed_z1))


def select_order(observations: Observations, guess: CalibrationGuess | None = None,
                 options: CalibrationOptions | None = None) -> OrderSelection:
    """Choose N by held-out poses: poses are split into ``cv_folds`` interleaved folds; for each
    fold and each candidate N the model is calibrated on the other poses and predicts the held-out
    points (with the estimated extrinsics and the known pose angles). The chosen N is the smallest
    whose held-out squared error exceeds the best one's by no more than one standard error of the
    paired per-point differences (the one-standard-error rule)."""
    guess = CalibrationGuess() if guess is None else guess
    opt = CalibrationOptions() if options is None else options
    poses = np.unique(observations.pose)
    fold_of_pose = {int(p): i % opt.cv_folds for i, p in enumerate(poses)}
    fold = np.array([fold_of_pose[int(p)] for p in observations.pose])
    orders = [int(n) for n in opt.order_candidates]
    per_point = [[] for _ in orders]          # held-out squared errors, paired across orders
    for f in range(opt.cv_folds):
        train, test = observations.subset(fold != f), observations.subset(fold == f)
        if len(test) == 0:
            continue
        for i, n in enumerate(orders):
            res = calibrate(train, guess, replace(opt, order=n, select_order=False))
            d = res.predict(test) - test.uv
            d = np.where(np.isfinite(d), d, 1e3)
            per_point[i].append(np.sum(d * d, axis=1))
    sq = np.array([np.concatenate(e) for e in per_point])          # (orders, held-out points)
    rms = np.sqrt(sq.mean(axis=1) / 2.0)
    best = int(np.argmin(rms))
    chosen = orders[best]
    for i, n in enumerate(orders[:best]):   # the smallest N not significantly worse than the best
        d = sq[i] - sq[best]
        if d.mean() <= d.std(ddof=1) / np.sqrt(len(d)):
            chosen = n
            break
    return OrderSelection(orders, [float(e) for e in rms], chosen)
