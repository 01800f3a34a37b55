"""The paper's three-step estimator (Section 3.2) with analytic Jacobians (pure, no I/O).

Step 1: Levenberg-Marquardt on the ideal equidistant model (Eq. 16's parameters).
Step 2: linear fit of a0, a2..aN to rho / tan(theta) = P(rho) with rho = f theta (Eq. 17).
Step 3: Levenberg-Marquardt on the polynomial model over Eq. 19's parameters (k = 1, s = 0 start).

B_Z_D1 is fixed (default 10) to fix the scale. Residuals are (u_hat - u, v_hat - v) per point; the
cost J of Eq. 15 is their sum of squares. Jacobians are analytic: d uv/dX and d uv/d intrinsics
(implicit function theorem for the polynomial root) chained with d X_C/d extrinsics of Eq. 3, in
one fused vectorised pass with the residuals (:class:`_Problem`). Plain least squares is solved by
our dense Levenberg-Marquardt on the 22 x 22 normal equations (:mod:`host.calibration.lm`, the
default) or by scipy.optimize.least_squares ('lm' = MINPACK, the reference; 'trf', always used
with a robust loss).

Beyond the paper: an optional robust loss with an outlier report (outliers are then dropped and the
inliers re-solved by plain least squares), and model-order selection of N by held-out poses
(:func:`select_order`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.optimize import least_squares

from host.calibration.geometry import AXIS_ORDERS, OFFSET_FORMS, R_C_P, R_P_B
from host.calibration.lm import LMResult, levenberg_marquardt
from host.calibration.models import EquidistantModel, ScaramuzzaModel, branch_end
from host.calibration.simulation import CalibrationGuess, Extrinsics, Observations
from host.errors import InputError

KERNEL_STATUS = "not built"      # why the compiled kernel is (not) in use, for tests and --help


def _load_kernel():
    """The compiled kernel (setup.py builds it; optional), or None: also when it was built from
    another version of _kernel.c than the one beside it (a stale build: pip install -e .
    rebuilds it). IRHS_KERNEL_PATH names another build of it to load instead (`make test` runs
    the kernel tests on a sanitizer build)."""
    global KERNEL_STATUS
    import hashlib
    import os
    from pathlib import Path
    path = os.environ.get("IRHS_KERNEL_PATH")
    if path:
        import importlib.util
        spec = importlib.util.spec_from_file_location("host.calibration._kernel", path)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        KERNEL_STATUS = f"loaded from IRHS_KERNEL_PATH={path}"
        return mod
    try:
        from host.calibration import _kernel as mod
    except ImportError:      # pragma: no cover - depends on the build
        return None
    src = Path(__file__).with_name("_kernel.c")
    if src.exists() and hashlib.sha256(src.read_bytes()).hexdigest() != mod.source_sha256:
        KERNEL_STATUS = f"stale: {mod.__file__} was built from another _kernel.c (pip install -e .)"
        return None
    KERNEL_STATUS = "built"
    return mod


_kernel = _load_kernel()

RHO_SCALE_PX = 100.0   # internal scaling of the polynomial coefficients: b_i = a_i * R^(i-1)
ROBUST_LOSSES = ("soft_l1", "huber", "cauchy", "arctan")
METHODS = ("dense", "lm", "trf")
JACOBIANS = ("analytic", "2-point", "2-point-model")
KERNELS = ("auto", "c", "numpy")
KERNEL_MAX_TARGETS = 1000          # _kernel.c's MAX_TARGETS
KERNEL_MAX_ORDER = 30              # _kernel.c's MAX_COEF - 2 (a0, a2..aN: N coefficients)


def kernel_available() -> bool:
    """True when the compiled residual/Jacobian (host.calibration._kernel) is built."""
    return _kernel is not None


@dataclass(frozen=True)
class CalibrationOptions:
    """How to calibrate. ``order`` is N of Eq. 11 (a0, a2..aN); ``fixed_z1`` the value of B_Z_D1;
    ``jacobian`` "analytic", or scipy's "2-point" finite differences (for comparison) of our
    fused residual ("2-point") or of the residual computed through the public model API
    ("2-point-model"); finite differences always use scipy (method "dense" then means "lm");
    ``method`` "dense" (default: our Levenberg-Marquardt on the normal equations,
    :mod:`host.calibration.lm`), scipy's "lm" (MINPACK, the reference) or "trf" for plain least
    squares (a robust loss always uses scipy's "trf");
    ``robust_loss`` one of ROBUST_LOSSES or None (plain least squares, the paper's);
    ``robust_scale_px`` the loss's soft threshold in step 3 (step 1: ``robust_scale_step1_px``,
    larger because the ideal model does not fit exactly); points whose residual exceeds
    ``outlier_sigma`` robust standard deviations (1.4826 MAD) are reported as outliers and,
    with ``refit_inliers``, dropped before a final plain least-squares solve.
    ``select_order``: choose N by held-out poses among ``order_candidates`` (see select_order).
    Tolerances mean MINPACK's tests with either LM solver: ``gtol`` bounds the cosine between the
    residual vector and every Jacobian column. 3e-4 is ~90x below the 1/sqrt(2n) of a random direction: it stops once the
    remaining gain along any parameter is ~1e-7 of the cost, far below the noise, instead of
    crawling along the long, nearly flat valleys of the target distances / camera offset
    (noise-free data never meet it: they stop on ``xtol`` at machine precision)."""

    order: int = 4
    offset_form: str = "printed"
    axis_order: str = "printed"          # geometry.AXIS_ORDERS
    fixed_z1: float = 10.0
    jacobian: str = "analytic"
    method: str = "dense"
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
    restart_step1_median_px: float | None = 3.0    # None: never restart step 1 (see calibrate)
    kernel: str = "auto"                 # KERNELS: "c" compiled, "numpy" reference, "auto" c if built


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
    return _points_in_camera_rpb(ex, R_P_B(obs.omega_x_deg, obs.omega_z_deg, ex.axis_order),
                                 obs.target_idx0)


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


class _Geometry:
    """What both steps share for one observation set: the rows sorted by target (so every
    target's Jacobian columns are nonzero on one contiguous block of rows), the table rotations
    R_P^B of each row and the map B (3n, 3K) with X_P = B @ targets."""

    def __init__(self, obs: Observations, n_targets: int, axis_order: str = "printed"):
        self.axis_order = axis_order
        tgt = np.asarray(obs.target_idx0, int)
        self.order = np.argsort(tgt, kind="stable")          # internal row i = input row order[i]
        self.inverse = np.argsort(self.order)
        self.n, self.K = len(tgt), n_targets
        tgt_s = tgt[self.order]
        self.bounds = np.searchsorted(tgt_s, np.arange(n_targets + 1))
        Rpb = R_P_B(np.asarray(obs.omega_x_deg)[self.order], np.asarray(obs.omega_z_deg)[self.order],
                    axis_order)
        self.RpbT = np.ascontiguousarray(Rpb.transpose(1, 2, 0))    # [l, j, i] = Rpb_i[l, j]
        self.bounds_f = self.bounds.astype(float)
        self.uv_t = np.ascontiguousarray(np.asarray(obs.uv, float)[self.order].T)   # (2, n)
        self._B = None

    @property
    def B(self):
        """The map (3n, 3K) with X_P = B @ targets (built on first use: the numpy reference)."""
        if self._B is None:
            B = np.zeros((3, self.n, 3 * self.K))
            for k in range(self.K):
                a, b = self.bounds[k], self.bounds[k + 1]
                B[:, a:b, 3 * k:3 * k + 3] = self.RpbT[:, :, a:b].transpose(0, 2, 1)
            self._B = B.reshape(3 * self.n, 3 * self.K)
        return self._B


class _Problem:
    """Residuals and analytic Jacobian of one step over the shared parameter layout:
    [targets (3K without B_Z_D1), alpha, beta, phi (rad), offset (3), intrinsics...].

    One fused, vectorised pass: :meth:`residual` computes the residuals and keeps its intermediate
    products (camera-frame points, rho, the field angle); :meth:`jacobian_t` builds J^T (P, 2n)
    from them into a preallocated buffer whose constant entries (zeros, the u0/v0 columns) are
    written once. Internally points are sorted by target (see :class:`_Geometry`); residuals and
    J rows are [u of every point, v of every point] in that order (contiguous writes);
    :meth:`residual_px` / :meth:`evaluate` give the input order. The polynomial root rho of every ray starts from the previous evaluation's rho
    (warm start) or a theta(rho) table, Newton polishes it, and it is checked to lie on the
    model's first increasing branch of theta(rho) (else it restarts from the table).
    Intrinsics: ideal [u0, v0, f_px]; polynomial [u0, v0, k, s, b0, b2..bN], b_i = a_i R^(i-1),
    R = RHO_SCALE_PX."""

    _LUT_N = 257

    def __init__(self, obs: Observations, n_targets: int, offset_form: str, z1: float,
                 kind: str, order: int, width: int, height: int, geometry: _Geometry | None = None,
                 axis_order: str = "printed", kernel: str = "auto"):
        self.obs, self.K, self.form, self.z1 = obs, n_targets, offset_form, z1
        self.kind, self.order, self.width, self.height = kind, order, width, height
        geo = self.geo = _Geometry(obs, n_targets, axis_order) if geometry is None else geometry
        n = self.n = len(obs)
        self.n_ext = 3 * n_targets - 1 + 6
        self.n_int = 3 if kind == "ideal" else 4 + order
        self.nx = self.n_ext + self.n_int
        self._o = 3 * n_targets - 1
        self._free_cols = np.delete(np.arange(3 * n_targets), 2)           # drop B_Z_D1
        self._pscale = RHO_SCALE_PX ** np.array([1.0] + [1.0 - i for i in range(2, order + 1)])  # da/db
        self._powers = [0] + list(range(2, order + 1))
        self._tg = np.empty(3 * n_targets)
        self._tg[2] = z1
        # (column, row slice, component j) of every free target coordinate
        self._tg_blocks = [(c, slice(geo.bounds[f // 3], geo.bounds[f // 3 + 1]), f % 3)
                           for c, f in enumerate(self._free_cols)]
        self._JT_buf = None                  # the numpy reference's J^T (made on first use)
        self._JX = np.empty((2, 3, n))
        self._W = np.empty((order, n))
        self._res = np.empty((2, n))
        self._state = None
        self._rho_prev = None
        self._rho_max = 4.0 * float(np.hypot(width, height))      # as the models' tables
        self._lut_unit = np.linspace(0.0, 1.0, self._LUT_N)
        self.jac_costs: list = []
        if kernel == "c" and _kernel is None:
            raise InputError(f"the compiled kernel is not in use ({KERNEL_STATUS}; pip install "
                             f"-e . builds it; use kernel 'numpy' or 'auto')", field="kernel",
                             value=kernel)
        fits = n_targets <= KERNEL_MAX_TARGETS and order <= KERNEL_MAX_ORDER
        if kernel == "c" and not fits:
            raise InputError(f"the compiled kernel takes at most {KERNEL_MAX_TARGETS} targets and "
                             f"order {KERNEL_MAX_ORDER} (use kernel 'numpy' or 'auto')",
                             field="kernel", value=f"{n_targets} targets, order {order}")
        self.kernel = "c" if kernel in ("c", "auto") and _kernel is not None and fits \
            else "numpy"
        self._cstate = None                  # (x, Jacobian written) of the latest C evaluation
        self._rho_c = np.zeros(n)            # the C kernel's roots (its warm start)
        self._Jc = np.empty((2 * n, self.nx)) if self.kernel == "c" else None   # its J (2n, P)
        self._c_warm = False                 # _rho_c holds roots of a previous evaluation
        self._pscale_t = tuple(self._pscale.tolist())

    @property
    def _JT(self):
        """The numpy reference's J^T buffer (P, 2, n); its constant entries are written once."""
        if self._JT_buf is None:
            self._JT_buf = np.zeros((self.nx, 2, self.n))
            self._JT_buf[self.n_ext, 0] = 1.0
            self._JT_buf[self.n_ext + 1, 1] = 1.0
        return self._JT_buf

    def reset_warm_start(self):
        """Forget the previous roots (the next evaluation starts cold): at the start of a solve."""
        self._rho_prev = None
        self._c_warm = False
        self._cstate = None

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
                        float(ang[2]), self.form, self.geo.axis_order)
        ip = x[self.n_ext:]
        if self.kind == "ideal":
            intr = EquidistantModel(float(ip[0]), float(ip[1]), float(ip[2]), self.width, self.height)
        else:
            a = tuple(float(v) for v in ip[4:] * self._pscale)
            intr = ScaramuzzaModel(float(ip[0]), float(ip[1]), float(ip[2]), float(ip[3]), a,
                                   self.width, self.height)
        return ex, intr

    # -- the polynomial root
    def _rho(self, c_full, theta, cot):
        """Smallest positive root rho of rho cot(theta) - P(rho) = 0 for every ray (the end of
        the first increasing branch of theta(rho) for rays past it, as the models' ``clamp``) and
        the mask of rays inside the branch."""
        cl = c_full.tolist()
        rho = self._rho_prev
        fresh = rho is None or len(rho) != len(theta)
        rho_end = None
        if not fresh:
            # warm: theta(rho) is certified increasing on [0, rho_hi] (so every ray with
            # theta <= theta(rho_hi) has its unique first-branch root there) without the roots
            rho_hi = 1.25 * float(rho.max()) + 1.0
            if rho_hi < self._rho_max and _increasing_up_to(cl, rho_hi):
                th_hi = math.atan2(rho_hi, _poly_scalar(cl, rho_hi))
                if float(theta.max()) <= th_hi:
                    rho_end, th_end = rho_hi, th_hi
            rho = rho.copy()
        if rho_end is None:
            rho_end = branch_end(c_full, self._rho_max)                    # as the models
            th_end = math.atan2(rho_end, _poly_scalar(cl, rho_end))
        ok = theta <= th_end
        all_ok = bool(ok.all())
        dc = [i * ci for i, ci in enumerate(cl)][1:]
        tol = 1e-13 * (1.0 + self._rho_max)
        if fresh:
            rho = self._rho_start(cl, rho_end, theta)
        for _attempt in range(2):
            converged = False
            for _ in range(_NEWTON_MAX_STEPS):
                P, dP = _horner2(rho, cl, dc)
                step = rho * cot
                step -= P
                dP -= cot
                step /= dP                     # = -(F / F'), F = rho cot(theta) - P(rho)
                if not all_ok:
                    step[~ok] = 0.0
                rho += step
                smax = float(np.max(np.abs(step)))
                if not smax > tol:                      # NaN: not converged
                    converged = True
                    break
                if smax < 1e-3:
                    # Newton's error bound |e_next| <= M |F''| / (2 min |F'|) step^2 (x10 margin)
                    # says whether the iterate is already within tol: one step saved
                    m = float(np.min(np.abs(dP)))
                    if m > 0.0 and 10.0 * _second_derivative_bound(cl, rho_end) \
                            / (2.0 * m) * smax * smax <= tol:
                        converged = True
                        break
            # the right root: on the first increasing branch [0, rho_end] (unique there)
            if converged:
                r_in = rho if all_ok else rho[ok]
                if r_in.size == 0 or (r_in.min() >= 0.0 and r_in.max() <= rho_end):
                    break
            if fresh:
                break
            rho_end = branch_end(c_full, self._rho_max)
            th_end = math.atan2(rho_end, _poly_scalar(cl, rho_end))
            ok = theta <= th_end
            all_ok = bool(ok.all())
            rho = self._rho_start(cl, rho_end, theta)
            fresh = True
        if not all_ok:
            rho[~ok] = rho_end
        self._rho_prev = rho
        return rho, ok

    def _rho_start(self, cl, rho_end, theta):
        """Cold start: rho from a theta(rho) table on the first branch."""
        g = self._lut_unit * rho_end
        th_g = np.arctan2(g, _horner(g, cl))
        inc = th_g[1:] > th_g[:-1]                   # round-off at the very end of the branch
        stop = self._LUT_N - 1 if inc.all() else int(np.argmin(inc))
        return np.interp(theta, th_g[:stop + 1], g[:stop + 1])

    # -- evaluation
    def residual(self, x):
        """Residuals (2n,) (model - measured: all u, then all v; rows sorted by target) at
        ``x``; keeps the state for :meth:`jacobian_t`. Returns an internal buffer."""
        if self.kernel == "c":
            self._evaluate_c(x, jac=False)
            return self._res.reshape(-1)
        return self._residual_numpy(x)

    def jacobian_t(self, x):
        """J^T (P, 2n) at ``x`` (after or without ``residual(x)``). Returns an internal buffer."""
        if self.kernel == "c":
            self._evaluate_c(x, jac=True)
            return self._Jc.T
        return self._jacobian_t_numpy(x)

    def _evaluate_c(self, x, jac: bool):
        """Residuals (and J) at ``x`` by the compiled kernel, into the residual buffer of the
        numpy reference and J (2n, P). The polynomial root starts from the previous evaluation's
        roots; the first increasing branch of theta(rho) is bounded by 1.25 x their maximum
        (+ 1 px) when the kernel can certify theta increasing up to there and every ray lies
        below that point's field angle, otherwise by the exact branch end (computed in C, as
        models.branch_end). Nothing is computed when the buffers already hold what is asked
        for at ``x``; a Jacobian right after the residual at the same ``x`` reuses its roots and
        branch end."""
        x = np.ascontiguousarray(x, float)
        key = x.tobytes()
        same = self._cstate is not None and self._cstate[0] == key
        if same and (self._cstate[1] or not jac):
            return
        self._state = None                        # the kernel writes the shared buffers
        _status, n_clamped, n_bad, rho_end = _kernel.evaluate(
            x, *self._kernel_problem(), self._cstate[2] if same else -1.0,
            self._c_warm or same, same, self._res, self._Jc if jac else None)
        self._kernel_wrote(key, jac, rho_end, n_clamped, n_bad)

    def _kernel_wrote(self, key: bytes, jac: bool, rho_end: float, n_clamped: int, n_bad: int):
        """Bookkeeping after the kernel wrote the buffers at the x whose bytes are ``key``."""
        self._c_warm = self.kind != "ideal"
        self.all_imaged = n_clamped == 0 and n_bad == 0
        self._cstate = (key, jac, rho_end)

    def _kernel_problem(self):
        """The kernel's problem arguments (z1 .. rho)."""
        geo = self.geo
        return (self.z1, self.K, self.form == "correct", geo.RpbT, geo.bounds_f, geo.uv_t,
                None if self.kind == "ideal" else self._pscale_t, self._rho_max, self._rho_c)

    def solve_lm(self, x0, ftol, xtol, gtol, max_nfev):
        """:func:`host.calibration.lm.levenberg_marquardt` from ``x0``: with the compiled
        kernel the whole solve runs in C (``_kernel.lm_solve``, the same algorithm and
        tests), else in Python on this problem's residual and Jacobian. Returns an LMResult."""
        self.reset_warm_start()
        if self.kernel != "c":
            return levenberg_marquardt(self.residual, self.jacobian_t, x0, ftol=ftol, xtol=xtol,
                                       gtol=gtol, max_nfev=max_nfev)
        x = np.array(x0, float)
        self._state = None                        # the kernel writes the shared buffers
        status, cost, nfev, njev, history, rho_end, j_valid, n_clamped, n_bad = _kernel.lm_solve(
            x, *self._kernel_problem(), self._res, self._Jc, float(ftol), float(xtol), float(gtol),
            int(max_nfev))
        self._kernel_wrote(x.tobytes(), bool(j_valid), rho_end, n_clamped, n_bad)
        return LMResult(x, 0.5 * cost, status, status not in ("max_nfev", "nonfinite"), nfev,
                        njev, history)

    def _residual_numpy(self, x):
        """The numpy reference of :meth:`residual` (keeps the state for the Jacobian)."""
        if self._state is not None and np.array_equal(self._state[0], x):
            return self._res.reshape(-1)
        self._cstate = None                       # the buffers now hold the numpy results
        o = self._o
        al, be, ph = x[o:o + 3]
        t = x[o + 3:o + 6]
        Ry, Rx, Rz = _rot("y", be), _rot("x", al), _rot("z", ph)
        RxRz = Rx @ Rz
        Rcp = Ry @ RxRz
        tg = self._tg
        tg[self._free_cols] = x[:o]
        XP = (self.geo.B @ tg).reshape(3, self.n)                             # (3, n)
        Y = XP - t[:, None] if self.form == "correct" else XP
        Xc = Rcp @ Y
        if self.form == "printed":
            Xc -= t[:, None]
        xx, yy, zz = Xc
        r = np.hypot(xx, yy)
        theta = np.arctan2(r, zz)
        inv_r = 1.0 / np.maximum(r, 1e-300)
        cx, sy = xx * inv_r, yy * inv_r
        ip = x[self.n_ext:]
        u0, v0 = ip[0], ip[1]
        if self.kind == "ideal":
            k, s = 1.0, 0.0
            rho = ip[2] * theta
            c_full = _ok = None
        else:
            k, s = ip[2], ip[3]
            c_full = np.zeros(self.order + 1)
            c_full[self._powers] = ip[4:] * self._pscale
            rho, _ok = self._rho(c_full, theta, zz * inv_r)
        vp = rho * sy
        up = rho * cx
        res = self._res
        obs = self.geo.uv_t
        ru = res[0]
        np.multiply(up, k, out=ru)
        if s != 0.0:
            ru += s * vp
        ru += u0
        ru -= obs[0]
        np.subtract(vp + v0, obs[1], out=res[1])
        out = res.reshape(-1)
        bad = None
        self.all_imaged = c_full is None or _ok.all()
        if c_full is not None and not c_full[0] > 0:
            bad = np.ones(self.n, bool)        # a0 <= 0: not a camera model (as the C kernel)
        elif not np.isfinite(out.sum()):
            bad = ~np.isfinite(res).all(0)
        if bad is not None and bad.any():    # keep residuals finite (never near a solution)
            res[:, bad] = 1e3 + np.array([[u0], [v0]]) - obs[:, bad]
            self.all_imaged = False
        else:
            bad = None
        self._state = (x.copy(), Ry, Rx, Rz, RxRz, Rcp, Y, Xc, r, theta, inv_r, cx, sy, rho,
                       up, vp, k, s, c_full, bad)
        return out

    def _jacobian_t_numpy(self, x):
        """The numpy reference of :meth:`jacobian_t`: J^T from the state of the numpy residual at
        ``x`` (evaluated first when it is not the latest call)."""
        if self._state is None or not np.array_equal(self._state[0], x):
            self._residual_numpy(x)
        (_, Ry, Rx, Rz, RxRz, Rcp, Y, Xc, r, theta, inv_r, cx, sy, rho, up, vp, k, s, c_full,
         bad) = self._state
        o, JT, ni = self._o, self._JT, self.n_ext
        zz = Xc[2]
        if c_full is None:                                 # ideal: rho = f theta
            f = x[ni + 2]
            inv_n2 = 1.0 / (r * r + zz * zz)
            drho_dr, drho_dz = f * zz * inv_n2, -f * r * inv_n2
            np.multiply(theta, cx, out=JT[ni + 2, 0])
            np.multiply(theta, sy, out=JT[ni + 2, 1])
        else:                                              # implicit function theorem on
            cl = c_full.tolist()                           # G = rho z - P(rho) r
            P, dP = _horner2(rho, cl, [i * ci for i, ci in enumerate(cl)][1:])
            iD = 1.0 / (zz - dP * r)
            drho_dr, drho_dz = P * iD, -rho * iD
            JT[ni + 2, 0] = up
            JT[ni + 3, 0] = vp
            # d rho / d b_i = r rho^i R^(1-i) / D for the powers 0, 2, 3, .., N
            W = self._W
            np.multiply(r, iD * RHO_SCALE_PX, out=W[0])
            rho_s = rho * (1.0 / RHO_SCALE_PX)
            np.multiply(W[0], rho_s * rho_s, out=W[1])
            for j in range(2, len(W)):
                np.multiply(W[j - 1], rho_s, out=W[j])
            blk = JT[ni + 4:]
            np.multiply(W, sy, out=blk[:, 1])
            np.multiply(W, k * cx + s * sy if (k != 1.0 or s != 0.0) else cx, out=blk[:, 0])
        q = rho * inv_r
        a = drho_dr - q
        acx, asy = a * cx, a * sy
        JX = self._JX                     # d uv / d Xc: image-plane rows, then [[k, s], [0, 1]]
        np.multiply(acx, sy, out=JX[1, 0])
        np.multiply(asy, sy, out=JX[1, 1])
        JX[1, 1] += q
        np.multiply(drho_dz, sy, out=JX[1, 2])
        np.multiply(acx, cx, out=JX[0, 0])
        JX[0, 0] += q
        JX[0, 1] = JX[1, 0]
        np.multiply(drho_dz, cx, out=JX[0, 2])
        if k != 1.0 or s != 0.0:
            JX[0] *= k
            JX[0] += s * JX[1]
        G = np.matmul(Rcp.T, JX)                         # [c, l, i] = sum_m JX[c,m,i] Rcp[m,l]
        # targets: d uv / d T = (JX Rcp) Rpb_i on each target's own block of rows
        RpbT = self.geo.RpbT
        H = G[:, 0, None, :] * RpbT[0]
        H += G[:, 1, None, :] * RpbT[1]
        H += G[:, 2, None, :] * RpbT[2]                                        # (2, 3, n)
        for c, rows, j in self._tg_blocks:
            JT[c, :, rows] = H[:, j, rows]
        # angles: dXc/dangle = dR Y
        # d R(axis, w)/dw = R(axis, w) K_axis: dRcp/d(alpha, beta, phi) = L_a K_a R_a
        dR = np.matmul(np.matmul(np.stack([Ry @ Rx, Ry, Rcp]), _K_XYZ), np.stack([Rz, RxRz, _I3]))
        dX = np.matmul(dR, Y)                                                  # (3 angles, 3, n)
        JT[o:o + 3] = np.einsum("cmi,ami->aci", JX, dX)
        # offset: -I (printed) or -Rcp (correct)
        np.negative((JX if self.form == "printed" else G).transpose(1, 0, 2), out=JT[o + 3:o + 6])
        if bad is not None:
            JT[:, :, bad] = 0.0
            JT[ni, 0, bad] = 1.0
            JT[ni + 1, 1, bad] = 1.0
        return JT.reshape(self.nx, 2 * self.n)

    def field_angles(self, x):
        """Field angles (rad) of the rows' camera-frame points at ``x`` (internal row order)."""
        self._residual_numpy(x)
        return self._state[9].copy()

    def residual_px(self, x):
        """Residuals (n, 2) at ``x`` in the input row order."""
        return self.residual(x).reshape(2, -1).T[self.geo.inverse]

    def residual_only(self, x):
        """Residuals as a fresh array (for scipy's finite-difference comparison)."""
        return self.residual(x).copy()

    def residual_model_api(self, x):
        """The same residuals computed through the public model API (Extrinsics, Eq. 3, the
        model's ``project``), as a user of scipy with a numerical Jacobian would write them
        (the finite-difference baseline ``jacobian="2-point-model"``)."""
        ex, intr = self.unpack(x)
        geo = self.geo
        tgt = np.asarray(self.obs.target_idx0, int)[geo.order]
        Xc = _points_in_camera_rpb(ex, geo.RpbT.transpose(2, 0, 1), tgt)
        if self.kind == "ideal":
            uv = intr.project(Xc)[0]
        else:
            uv = intr.project_jac(Xc, jac=False, clamp=True)[0]
        uv = np.where(np.isfinite(uv), uv, np.array([intr.u0, intr.v0]) + 1e3)
        return (uv.T - geo.uv_t).ravel()

    def evaluate(self, x):
        """(residuals (2n,), J (2n, P) (internal row order), camera-frame points (n, 3) and
        model pixels (n, 2) in the input row order) at ``x``."""
        r = self.residual(x).copy()
        J = self.jacobian_t(x).T.copy()
        inv = self.geo.inverse
        self._residual_numpy(x)
        Xc = self._state[7].T[inv].copy()
        return r, J, Xc, r.reshape(2, -1).T[inv] + np.asarray(self.obs.uv, float)

    def fun(self, x):
        return self.residual(x).copy()      # copies: MINPACK works on its arrays in place

    def jac(self, x):
        r = self.residual(x)
        self.jac_costs.append(float(r @ r))
        return self.jacobian_t(x).T.copy()


_NEWTON_MAX_STEPS = 10
_I3 = np.eye(3)
# R(axis, w)^-1 dR(axis, w)/dw for the printed matrices of Eqs. 4-5 (x, y, z)
_K_XYZ = np.array([[[0, 0, 0], [0, 0, 1], [0, -1, 0]],
                   [[0, 0, -1], [0, 0, 0], [1, 0, 0]],
                   [[0, 1, 0], [-1, 0, 0], [0, 0, 0]]], float)


def _poly_scalar(c, x: float) -> float:
    """P(x) for a float x and ascending coefficients c."""
    p = 0.0
    for ci in reversed(c):
        p = p * x + ci
    return p


def _second_derivative_bound(c, rho_hi: float) -> float:
    """max |P''(rho)| over [0, rho_hi] (bound: sum i (i - 1) |c_i| rho_hi^(i - 2))."""
    return sum(i * (i - 1) * abs(c[i]) * rho_hi ** (i - 2) for i in range(2, len(c)))


def _increasing_up_to(c, rho_hi: float) -> bool:
    """True when theta(rho) = atan2(rho, P(rho)) is certainly increasing on [0, rho_hi]:
    d theta/d rho has the sign of Q(rho) = sum (1 - i) c_i rho^i, and Q >= q_0 + (its negative
    terms at rho_hi) > 0 there (a cheap sufficient test; the exact branch end otherwise)."""
    q0 = c[0]
    low = q0
    for i in range(2, len(c)):
        qi = (1 - i) * c[i]
        if qi < 0.0:
            low += qi * rho_hi ** i
    return q0 > 0.0 and low > 0.0


def _horner(x, c):
    """P(x) for ascending coefficients c (a list of floats; zero coefficients skipped), in as
    few array operations as possible (the arrays are short: call overhead dominates)."""
    if len(c) == 1:
        return np.full_like(x, c[0])
    p = x * c[-1]
    if c[-2] != 0.0:
        p += c[-2]
    for ci in c[-3::-1]:
        p *= x
        if ci != 0.0:
            p += ci
    return p


def _horner2(x, c, dc):
    """(P(x), P'(x)) for ascending coefficients c and dc = those of P' (lists of floats)."""
    return _horner(x, c), _horner(x, dc)


def _solve(prob: _Problem, x0, opt: CalibrationOptions, loss=None, f_scale=1.0):
    """One least-squares step: our dense LM (default), or scipy's least_squares ('lm' = MINPACK,
    'trf'; always for a robust loss or a finite-difference Jacobian). Returns (result with x,
    success, message, nfev, njev; cost at every accepted iterate)."""
    prob.jac_costs = []
    prob.reset_warm_start()
    analytic = opt.jacobian == "analytic"
    if loss is None and analytic and opt.method == "dense":
        res = prob.solve_lm(x0, opt.ftol, opt.xtol, opt.gtol, opt.max_nfev)
        return res, list(res.cost_history)
    jac = prob.jac if analytic else "2-point"
    fun = prob.fun if analytic else (prob.residual_model_api if opt.jacobian == "2-point-model"
                                     else prob.residual_only)
    # max_nfev counts Jacobian evaluations too for finite differences: scale it alike
    nfev = opt.max_nfev if analytic else opt.max_nfev * (prob.nx + 1)
    if loss is None and opt.method in ("lm", "dense"):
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
    JT = prob.jacobian_t(x)
    A = JT @ JT.T
    d = A.diagonal()
    if not np.all(np.isfinite(A)) or np.any(d <= 0):
        raise InputError(f"degenerate pose set: some parameters are not observed ({what})",
                         field="pose", value=len(np.unique(prob.obs.pose)))
    inv = 1.0 / np.sqrt(d)                       # the column-normalised J's normal matrix
    ev = np.linalg.eigvalsh(A * inv[:, None] * inv[None, :])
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


def mirror_ideal(ex: Extrinsics, ideal: EquidistantModel):
    """The exact twin of an ideal-model solution: (f, alpha, beta, phi, t) and (-f, -alpha,
    -beta, phi + 180 deg, t') project every point to the same pixel, because
    R(Z, pi) R(Y, b) R(X, a) R(Z, phi) = R(Y, -b) R(X, -a) R(Z, phi + pi) and R(Z, pi) flips the
    signs of x and y in the camera frame, as -f does; t' = (-tx, -ty, tz) for the printed offset
    form (t in the camera frame), t' = t for the correct one. Step 1 sometimes ends at f < 0 from
    a poor guess of phi; its twin with f > 0 is the start step 2 needs."""
    t = np.asarray(ex.camera_xyz, float).copy()
    if ex.offset_form == "printed":
        t[:2] = -t[:2]
    phi = float(ex.phi_deg) + 180.0
    phi = (phi + 180.0) % 360.0 - 180.0 if abs(phi) > 180.0 else phi
    twin = replace(ex, camera_xyz=t, alpha_deg=-float(ex.alpha_deg),
                   beta_deg=-float(ex.beta_deg), phi_deg=phi)
    return twin, EquidistantModel(ideal.u0, ideal.v0, -ideal.f_px, ideal.width, ideal.height)


def _step1_median_px(prob: _Problem, res) -> float:
    """Median point error (px, |(du, dv)| per point) of the ideal-model fit at ``res.x`` (inf
    when not finite)."""
    r = prob.residual(res.x).reshape(2, -1)
    m = float(np.median(np.hypot(r[0], r[1])))
    return m if math.isfinite(m) else math.inf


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
    if opt.axis_order not in AXIS_ORDERS:
        raise InputError(f"must be one of {AXIS_ORDERS}", field="axis_order", value=opt.axis_order)
    if opt.robust_loss is not None and opt.robust_loss not in ROBUST_LOSSES:
        raise InputError(f"must be one of {ROBUST_LOSSES}", field="robust_loss", value=opt.robust_loss)
    if opt.jacobian not in JACOBIANS:
        raise InputError(f"must be one of {JACOBIANS}", field="jacobian", value=opt.jacobian)
    if opt.kernel not in KERNELS:
        raise InputError(f"must be one of {KERNELS}", field="kernel", value=opt.kernel)
    if opt.method not in METHODS:
        raise InputError(f"must be one of {METHODS}", field="method", value=opt.method)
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
                     float(guess.beta_deg), float(guess.phi_deg), opt.offset_form, opt.axis_order)
    W, H = int(guess.width), int(guess.height)

    # step 1: ideal model
    geo = _Geometry(observations, K, opt.axis_order)
    p1 = _Problem(observations, K, opt.offset_form, opt.fixed_z1, "ideal", opt.order, W, H, geo,
                  opt.axis_order, opt.kernel)
    ideal0 = EquidistantModel(guess.u0, guess.v0, guess.f_px, W, H)
    x1 = p1.pack(ex0, ideal0)
    _check_rank(p1, _generic_point(p1, x1), "step 1")
    loss = opt.robust_loss
    res1, hist1 = _solve(p1, x1, opt, loss, opt.robust_scale_step1_px)
    restart_note = ""
    med1 = _step1_median_px(p1, res1)
    if opt.restart_step1_median_px is not None and not (
            res1.success and med1 <= opt.restart_step1_median_px):
        # a gross error of the guess (the camera's roll phi off by ~90 deg or more leaves step 1
        # in a wrong basin): also start from phi + 90, - 90, + 180; a restart is kept only if
        # it converged and its median point error is below 0.9 x the guess's (the median: the
        # same test with a robust loss, whose fit outliers would dominate an MRE)
        best = (med1, res1, hist1, 0.0)
        for dphi in (90.0, -90.0, 180.0):
            xr = p1.pack(replace(ex0, phi_deg=ex0.phi_deg + dphi), ideal0)
            r, h = _solve(p1, xr, opt, loss, opt.robust_scale_step1_px)
            m = _step1_median_px(p1, r)
            if r.success and m < 0.9 * best[0]:
                best = (m, r, h, dphi)
        if best[3] != 0.0:
            restart_note = (f" step 1 restarted: from the guess it ended at a median point error "
                            f"of {med1:.3g} px, from phi {best[3]:+.0f} deg at {best[0]:.3g} px;")
            res1, hist1 = best[1], best[2]
        else:
            restart_note = (f" step 1 ended at a median point error of {med1:.3g} px; restarts "
                            f"from phi +90/-90/+180 deg did not do better;")
    ex1, ideal = p1.unpack(res1.x)
    if ideal.f_px < 0:                  # the ideal model's mirror: the same fit with f > 0
        ex1, ideal = mirror_ideal(ex1, ideal)
        restart_note += " step 1 ended at f < 0: mapped to its mirror (f, alpha, beta, phi + 180);"

    # step 2: polynomial from the ideal model over the observed field
    th = p1.field_angles(res1.x)
    a_init = step2_polynomial(ideal.f_px, opt.order, float(th.min()), float(th.max()))

    # step 3: full model
    def step3(obs, ex_start, intr_start, geometry=None):
        p3 = _Problem(obs, K, opt.offset_form, opt.fixed_z1, "poly", opt.order, W, H, geometry,
                      opt.axis_order, opt.kernel)
        x3 = p3.pack(ex_start, intr_start)
        return p3, x3

    intr0 = ScaramuzzaModel(ideal.u0, ideal.v0, 1.0, 0.0, a_init, W, H)
    p3, x3 = step3(observations, ex1, intr0, geo)
    res3, hist3 = _solve(p3, x3, opt, loss, opt.robust_scale_px)
    converged = bool(res1.success and res3.success)
    iterations = len(hist1) + len(hist3) - 2
    message = f"step 1: {res1.message}{restart_note} step 3: {res3.message}"
    inliers = np.ones(len(observations), bool)
    outliers = []
    if loss is not None:
        r_px = p3.residual_px(res3.x)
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
    r3 = p3.residual(res3.x)
    std = _std(p3, res3.x, r3, p3.jacobian_t(res3.x).T)
    if p3.n == len(observations) and p3.all_imaged:
        all_res = p3.residual_px(res3.x)          # = predict_uv(...) - uv, without re-solving
    else:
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
