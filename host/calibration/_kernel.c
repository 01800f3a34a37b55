/* Compiled residual and analytic Jacobian of the estimator's fused problem (pure, no I/O).
 *
 * The same mathematics as the numpy reference in host/calibration/estimator.py (_Problem.residual
 * and _Problem.jacobian_t), one pass per point instead of one numpy call per operation: with
 * ~665 points the numpy version is dominated by call overhead. Built by setup.py as the optional
 * extension module host.calibration._kernel; without it the estimator uses the numpy reference.
 * tests/calibration/test_kernel.py checks both agree.
 *
 * Parameter layout of x (as _Problem): [targets (3K, without index 2 = B_Z_D1), alpha, beta, phi
 * (rad), offset (3), intrinsics]; intrinsics: ideal [u0, v0, f_px], polynomial [u0, v0, k, s, b0,
 * b2..bN] with a_i = b_i pscale_i (pscale passed by the caller).
 * Rows are sorted by target: target k owns rows bounds[k] .. bounds[k+1]-1.
 * RpbT[(l*3 + j)*n + i] = R_P^B of row i, element (l, j).
 * Residuals res[c*n + i] (c = 0: u, 1: v) = model - measured; J (2n, P) row-major:
 * J[(c*n + i)*P + p].
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

#define MAX_COEF 32
#ifndef KERNEL_SOURCE_SHA256          /* setup.py passes the sha256 of this file */
#define KERNEL_SOURCE_SHA256 "unknown"
#endif
#define RHO_SCALE_PX 100.0
#define ROOT_MAX_STEPS 100

static void rot(char axis, double w, double R[9]) {
    /* the printed matrices of Eqs. 4-5 */
    double c = cos(w), s = sin(w);
    double X[9] = {1, 0, 0, 0, c, s, 0, -s, c};
    double Y[9] = {c, 0, -s, 0, 1, 0, s, 0, c};
    double Z[9] = {c, s, 0, -s, c, 0, 0, 0, 1};
    memcpy(R, axis == 'x' ? X : (axis == 'y' ? Y : Z), sizeof X);
}

static void mul3(const double A[9], const double B[9], double C[9]) {
    double T[9];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            T[3 * i + j] = A[3 * i] * B[j] + A[3 * i + 1] * B[3 + j] + A[3 * i + 2] * B[6 + j];
    memcpy(C, T, sizeof T);
}

/* R(axis, w)^-1 dR(axis, w)/dw for the printed matrices */
static const double KX[9] = {0, 0, 0, 0, 0, 1, 0, -1, 0};
static const double KY[9] = {0, 0, -1, 0, 0, 0, 1, 0, 0};
static const double KZ[9] = {0, 1, 0, -1, 0, 0, 0, 0, 0};

static inline void horner2(const double *c, int nc, double x, double *P, double *dP) {
    double p = c[nc - 1], d = 0.0;
    for (int i = nc - 2; i >= 0; i--) {
        d = d * x + p;
        p = p * x + c[i];
    }
    *P = p;
    *dP = d;
}

/* P, P' and P''/2 */
static inline void horner3(const double *c, int nc, double x, double *P, double *dP, double *hP) {
    double p = c[nc - 1], d = 0.0, h = 0.0;
    for (int i = nc - 2; i >= 0; i--) {
        h = h * x + d;
        d = d * x + p;
        p = p * x + c[i];
    }
    *P = p;
    *dP = d;
    *hP = h;
}

/* The root rho in [0, rho_end] of F(rho) = rho z - P(rho) r (unique on the first increasing
 * branch of theta(rho) = atan2(rho, P(rho)), where F(0) = -a0 r < 0 <= F(rho_end)): Newton from
 * ``start``, safeguarded by bisection of the bracket (rtsafe). */
static double solve_root(const double *c, int nc, double z, double r, double start,
                         double rho_end, double tol) {
    double lo = 0.0, hi = rho_end, rho = start;
    double P_end, dP_end;
    horner2(c, nc, rho_end, &P_end, &dP_end);
    if (!(c[0] * r > 0.0 && rho_end * z - P_end * r >= 0.0)) {
        /* no bracket: a ray on the optical axis (r = 0, root 0) or rounding at the branch end
         * (a0 <= 0 never gets here: eval_core makes those points bad): plain Newton */
        for (int it = 0; it < 10; it++) {
            double P, dP;
            horner2(c, nc, rho, &P, &dP);
            double step = (rho * z - P * r) / (z - dP * r);
            if (!isfinite(step)) break;
            rho -= step;
            if (fabs(step) <= tol) break;
        }
        return rho;
    }
    if (!(rho >= lo && rho <= hi)) rho = 0.5 * (lo + hi);
    for (int it = 0; it < ROOT_MAX_STEPS; it++) {
        double P, dP, hP;
        horner3(c, nc, rho, &P, &dP, &hP);
        double F = rho * z - P * r;
        if (F == 0.0) return rho;
        if (F < 0.0) lo = rho; else hi = rho;
        double dF = z - dP * r;
        double nxt = rho - F / dF;
        int newton = nxt >= lo && nxt <= hi;        /* closed: the root may be lo */
        if (!newton) nxt = 0.5 * (lo + hi);
        double step = fabs(nxt - rho);
        rho = nxt;
        if (step <= tol || hi - lo <= tol) break;
        /* after a Newton step the error is ~ |F''| / (2 |F'|) step^2: stop when that is below
         * tol / 1000 (saves the confirming iteration) */
        if (newton && step < 1e-3 && 1e3 * fabs(hP * r) * step * step <= tol * fabs(dF)) break;
    }
    return rho;
}

/* ------------------------------------------------------------------------------ the problem */
typedef struct {
    Py_buffer b;
    int held;
} buf_t;

static int get_buf(PyObject *obj, buf_t *out, int writable, Py_ssize_t n_doubles, const char *name) {
    out->held = 0;
    if (obj == Py_None) return 1;
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, &out->b, flags) < 0) return 0;
    out->held = 1;
    if (out->b.itemsize != 8 || out->b.format == NULL || strcmp(out->b.format, "d") != 0 ||
        out->b.len != n_doubles * 8) {
        PyErr_Format(PyExc_ValueError, "%s: expected %zd contiguous float64 values, got %zd bytes",
                     name, n_doubles, out->b.len);
        return 0;
    }
    return 1;
}

static void release(buf_t *bufs, int count) {
    for (int i = 0; i < count; i++)
        if (bufs[i].held) PyBuffer_Release(&bufs[i].b);
}

#define MAX_TARGETS 1000

/* What every evaluation of one problem shares (the buffers belong to the caller). */
typedef struct {
    Py_ssize_t n;                  /* points */
    int K, correct, poly, npsc, nx, n_ext, o;
    double z1, rho_limit;
    double psc[MAX_COEF];
    const double *RpbT, *uv;
    double *rho_buf;
    long bounds[MAX_TARGETS + 1];
    int col_target[3 * MAX_TARGETS], col_comp[3 * MAX_TARGETS];
    buf_t bufs[4];                 /* RpbT, bounds, uv_t, rho */
} problem_t;

/* Fill ``P`` from (z1, n_targets, correct, RpbT, bounds, uv_t, pscale, rho_limit, rho). */
static int parse_problem(problem_t *P, double z1, int K, int correct, PyObject *oR, PyObject *ob,
                         PyObject *ouv, PyObject *opsc, double rho_limit, PyObject *orho) {
    memset(P->bufs, 0, sizeof P->bufs);
    if (K < 1 || K > MAX_TARGETS) {
        PyErr_SetString(PyExc_ValueError, "n_targets out of range");
        return 0;
    }
    P->K = K;
    P->correct = correct;
    P->z1 = z1;
    P->rho_limit = rho_limit;
    P->poly = opsc != Py_None;
    P->npsc = 0;
    if (P->poly) {
        PyObject *seq = PySequence_Fast(opsc, "pscale must be a sequence");
        if (!seq) return 0;
        P->npsc = (int)PySequence_Fast_GET_SIZE(seq);
        if (P->npsc < 1 || P->npsc > MAX_COEF - 1) {
            Py_DECREF(seq);
            PyErr_SetString(PyExc_ValueError, "pscale: 1 to 31 coefficients");
            return 0;
        }
        for (int i = 0; i < P->npsc; i++)
            P->psc[i] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(seq, i));
        Py_DECREF(seq);
        if (PyErr_Occurred()) return 0;
    }
    P->o = 3 * K - 1;
    P->n_ext = 3 * K - 1 + 6;
    P->nx = P->n_ext + (P->poly ? 4 + P->npsc : 3);   /* u0 v0 k s b0 b2..bN  /  u0 v0 f */
    Py_buffer uvb;
    if (PyObject_GetBuffer(ouv, &uvb, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return 0;
    P->n = uvb.len / 16;
    PyBuffer_Release(&uvb);
    Py_ssize_t n = P->n;
    if (!get_buf(oR, &P->bufs[0], 0, 9 * n, "RpbT") || !get_buf(ob, &P->bufs[1], 0, K + 1, "bounds") ||
        !get_buf(ouv, &P->bufs[2], 0, 2 * n, "uv_t") || !get_buf(orho, &P->bufs[3], 1, n, "rho"))
        return 0;
    if (!P->bufs[0].held || !P->bufs[1].held || !P->bufs[2].held || !P->bufs[3].held) {
        PyErr_SetString(PyExc_ValueError, "RpbT, bounds, uv_t and rho are required");
        return 0;
    }
    P->RpbT = P->bufs[0].b.buf;
    P->uv = P->bufs[2].b.buf;
    P->rho_buf = P->bufs[3].b.buf;
    const double *bnd = P->bufs[1].b.buf;
    for (int kk = 0; kk <= K; kk++) {      /* whole numbers in [0, n], checked before the cast */
        double b = bnd[kk];
        if (!(b >= 0.0 && b <= (double)n && b == floor(b))) {
            PyErr_SetString(PyExc_ValueError, "bounds must be whole row numbers in [0, n]");
            return 0;
        }
        P->bounds[kk] = (long)b;
    }
    for (int kk = 0; kk < K; kk++)
        if (P->bounds[kk] > P->bounds[kk + 1]) P->bounds[K] = -1;
    if (P->bounds[0] != 0 || P->bounds[K] != n) {
        PyErr_SetString(PyExc_ValueError, "bounds must cover the rows in order");
        return 0;
    }
    for (int f = 0, col = 0; f < 3 * K; f++) {    /* free target column -> (target, x/y/z) */
        if (f == 2) continue;
        P->col_target[col] = f / 3;
        P->col_comp[col++] = f % 3;
    }
    return 1;
}

static void release_problem(problem_t *P) { release(P->bufs, 4); }

/* theta(rho) = atan2(rho, P(rho)) is certainly increasing on [0, rho_hi]: d theta / d rho has the
 * sign of Q(rho) = sum (1 - i) c_i rho^i, and Q >= q_0 + (its negative terms at rho_hi) > 0
 * (a cheap sufficient test; the estimator's _increasing_up_to) */
static int increasing_up_to(const double *c, int nc, double rho_hi) {
    double low = c[0], pw = rho_hi;
    for (int i = 1; i < nc; i++, pw *= rho_hi) {
        double qi = (1 - i) * c[i];
        if (qi < 0.0) low += qi * pw;
    }
    return c[0] > 0.0 && low > 0.0;
}

static double polyval_c(const double *q, int d, double x) {
    double p = q[d];
    for (int i = d - 1; i >= 0; i--) p = p * x + q[i];
    return p;
}

/* The real roots of q (ascending coefficients, degree d) in [lo, hi], ascending, into out;
 * returns how many. The roots of q' split [lo, hi] into monotone pieces; a sign change on a
 * piece is bisected to the last bit, and an extremum where |q| is within 1e-12 of the size of
 * its terms counts as a (double) root, so that a narrow dip down to zero is not missed (the
 * numpy reference takes the roots of the companion matrix: models.branch_end). */
static int real_roots(const double *q, int d, double lo, double hi, double *out) {
    while (d > 0 && q[d] == 0.0) d--;
    if (d == 0) return 0;
    double dq[MAX_COEF], crit[MAX_COEF], pts[MAX_COEF + 2];
    for (int i = 1; i <= d; i++) dq[i - 1] = i * q[i];
    int ncr = real_roots(dq, d - 1, lo, hi, crit);
    int np_ = 0, cnt = 0;
    pts[np_++] = lo;
    for (int j = 0; j < ncr; j++) if (crit[j] > lo && crit[j] < hi) pts[np_++] = crit[j];
    pts[np_++] = hi;
    for (int j = 0; j + 1 < np_; j++) {
        double l = pts[j], h = pts[j + 1], fl = polyval_c(q, d, l), fh = polyval_c(q, d, h);
        if (j > 0) {                  /* l is an extremum: a touching (double) root? */
            double scale = 0.0, pw = 1.0;
            for (int i = 0; i <= d; i++, pw *= fabs(l)) scale += fabs(q[i]) * pw;
            if (fabs(fl) <= 1e-12 * scale) {
                if (cnt == 0 || out[cnt - 1] < l) out[cnt++] = l;
                continue;
            }
        } else if (fl == 0.0) {
            out[cnt++] = l;
            continue;
        }
        if ((fl < 0.0) == (fh < 0.0) || fh == 0.0) continue;
        for (int it = 0; it < 200; it++) {             /* bisection of the sign change */
            double mid = 0.5 * (l + h);
            if (mid <= l || mid >= h) break;
            double fm = polyval_c(q, d, mid);
            if ((fm < 0.0) == (fl < 0.0)) { l = mid; fl = fm; } else h = mid;
        }
        out[cnt++] = h;
    }
    if (polyval_c(q, d, hi) == 0.0 && (cnt == 0 || out[cnt - 1] < hi)) out[cnt++] = hi;
    return cnt;
}

/* End of the first increasing branch of theta(rho) = atan2(rho, P(rho)): the smallest positive
 * root of P(rho) - rho P'(rho) = sum (1 - i) c_i rho^i, at most rho_limit (models.branch_end). */
static double branch_end_c(const double *c, int nc, double rho_limit) {
    double q[MAX_COEF], roots[MAX_COEF];
    for (int i = 0; i < nc; i++) q[i] = (1 - i) * c[i];
    int nr = real_roots(q, nc - 1, 0.0, rho_limit, roots);
    for (int j = 0; j < nr; j++) if (roots[j] > 0.0) return roots[j];
    return rho_limit;
}

/* Residuals (and J when ``JT`` is not NULL) at ``x``. ``rho_end`` > 0: the branch end; <= 0:
 * certify one from the previous roots (see evaluate's doc), else the exact one. Returns 0; the
 * branch end used in *rho_end_out. A polynomial with a0 <= 0 is not a camera model (P(0) <= 0:
 * the optical axis does not look forwards): every point is then a bad point, as in the numpy
 * reference. */
static int eval_core(const problem_t *P, const double *x, double rho_end, int warm, int roots_exact,
                     double *res, double *JT, double *rho_end_out, int *n_clamped_out,
                     int *n_bad_out) {
    const Py_ssize_t n = P->n;
    const int K = P->K, correct = P->correct, poly = P->poly, npsc = P->npsc, nx = P->nx;
    const int n_ext = P->n_ext, o = P->o;
    const double *RpbT = P->RpbT, *uv = P->uv, *psc = P->psc;
    const int *col_target = P->col_target, *col_comp = P->col_comp;
    double *rho_buf = P->rho_buf;
    roots_exact = roots_exact && warm && (!poly || rho_end > 0.0);
    const int nc = poly ? npsc + 1 : 0;                  /* a0, 0, a2..aN */
    double c[MAX_COEF];
    double tg[3 * MAX_TARGETS];
    for (int f = 0, col = 0; f < 3 * K; f++) tg[f] = (f == 2) ? P->z1 : x[col++];
    const double al = x[o], be = x[o + 1], ph = x[o + 2];
    const double *t = x + o + 3;
    const double *ip = x + n_ext;
    const double u0 = ip[0], v0 = ip[1];
    const double k = poly ? ip[2] : 1.0, s = poly ? ip[3] : 0.0;
    const double f_px = poly ? 0.0 : ip[2];
    double Ry[9], Rx[9], Rz[9], RxRz[9], Rcp[9], RyRx[9], dR[3][9], T[9];
    rot('y', be, Ry); rot('x', al, Rx); rot('z', ph, Rz);
    mul3(Rx, Rz, RxRz);
    mul3(Ry, RxRz, Rcp);
    mul3(Ry, Rx, RyRx);
    mul3(RyRx, KX, T); mul3(T, Rz, dR[0]);      /* d Rcp / d alpha = Ry Rx Kx Rz */
    mul3(Ry, KY, T); mul3(T, RxRz, dR[1]);      /* d Rcp / d beta  = Ry Ky Rx Rz */
    mul3(Rcp, KZ, dR[2]);                       /* d Rcp / d phi   = Ry Rx Rz Kz */
    int exact = 1;
    double th_end = 0.0;
    *rho_end_out = rho_end;
    *n_clamped_out = *n_bad_out = 0;
    int all_bad = 0;
    if (poly) {
        c[0] = ip[4] * psc[0];
        c[1] = 0.0;
        for (int j = 1; j < npsc; j++) c[j + 1] = ip[4 + j] * psc[j];
        all_bad = !(c[0] > 0.0);
        if (all_bad) rho_end = P->rho_limit;
        if (!(rho_end > 0.0)) {                 /* certify a bound from the previous roots */
            double rmax = 0.0;
            for (Py_ssize_t i = 0; i < n; i++) if (rho_buf[i] > rmax) rmax = rho_buf[i];
            double rho_hi = 1.25 * rmax + 1.0;
            if (warm && rho_hi < P->rho_limit && increasing_up_to(c, nc, rho_hi)) {
                rho_end = rho_hi;
                exact = 0;
            } else {
                rho_end = branch_end_c(c, nc, P->rho_limit);
            }
        }
    }
    double P_end = 0.0, dP_end = 0.0;
    if (poly) {
        horner2(c, nc, rho_end, &P_end, &dP_end);
        th_end = atan2(rho_end, P_end);
    }
    *rho_end_out = rho_end;
    double tol = 1e-13 * (1.0 + rho_end);
    double sin_end = poly ? sin(th_end) : 1.0, cos_end = poly ? cos(th_end) : -1.0;
    int status = 0, n_clamped = 0, n_bad = 0;
restart:
    for (int pass = (poly && !exact) ? 0 : 1; pass < 2; pass++) {
        for (int kk = 0; kk < K; kk++) {
            const double *tk = tg + 3 * kk;
            for (long i = P->bounds[kk]; i < P->bounds[kk + 1]; i++) {
                double XP[3], Y[3], Xc[3];
                for (int l = 0; l < 3; l++)
                    XP[l] = RpbT[(3 * l) * n + i] * tk[0] + RpbT[(3 * l + 1) * n + i] * tk[1] +
                            RpbT[(3 * l + 2) * n + i] * tk[2];
                for (int l = 0; l < 3; l++) Y[l] = correct ? XP[l] - t[l] : XP[l];
                for (int l = 0; l < 3; l++) {
                    Xc[l] = Rcp[3 * l] * Y[0] + Rcp[3 * l + 1] * Y[1] + Rcp[3 * l + 2] * Y[2];
                    if (!correct) Xc[l] -= t[l];
                }
                const double xx = Xc[0], yy = Xc[1], zz = Xc[2];
                double r = sqrt(xx * xx + yy * yy);
                if (!(r > 1e-150 && r < 1e150)) r = hypot(xx, yy);   /* no over/underflow */
                /* theta <= th_end  <=>  sin(th_end - theta) >= 0 (both in [0, pi]) */
                const int inside = zz * sin_end - r * cos_end >= 0.0;
                if (pass == 0) {
                    if (!inside) {       /* past the certified bound: the exact branch end */
                        rho_end = branch_end_c(c, nc, P->rho_limit);
                        horner2(c, nc, rho_end, &P_end, &dP_end);
                        th_end = atan2(rho_end, P_end);
                        tol = 1e-13 * (1.0 + rho_end);
                        sin_end = sin(th_end);
                        cos_end = cos(th_end);
                        exact = 1;
                        *rho_end_out = rho_end;
                        goto restart;
                    }
                    continue;
                }
                /* theta: the ideal model (kept in rho for the Jacobian at the same x), cold start */
                double theta = 0.0;
                if (!poly && roots_exact) theta = rho_buf[i];
                else if (!poly || !warm) theta = atan2(r, zz);
                const double inv_r = 1.0 / (r > 1e-300 ? r : 1e-300);
                const double cx = xx * inv_r, sy = yy * inv_r;
                double rho;
                if (all_bad) {
                    rho = 0.0;
                } else if (!poly) {
                    rho = f_px * theta;
                    rho_buf[i] = theta;
                } else if (inside) {
                    double start = warm ? rho_buf[i] : (th_end > 0 ? rho_end * theta / th_end : 0.0);
                    rho = roots_exact ? start : solve_root(c, nc, zz, r, start, rho_end, tol);
                } else {
                    rho = rho_end;
                    n_clamped++;
                }
                if (poly) rho_buf[i] = rho;
                const double up = rho * cx, vp = rho * sy;
                double ru = k * up + s * vp + u0 - uv[i];
                double rv = vp + v0 - uv[n + i];
                int bad = all_bad || !(isfinite(ru) && isfinite(rv));
                if (bad) {     /* keep residuals finite (never happens near a solution) */
                    ru = 1e3 + u0 - uv[i];
                    rv = 1e3 + v0 - uv[n + i];
                    n_bad++;
                }
                res[i] = ru;
                res[n + i] = rv;
                if (!JT) continue;
#define J(p, comp) JT[((long)(comp) * n + i) * nx + (p)]     /* J (2n, P), row-major */
                if (bad) {
                    for (int p = 0; p < nx; p++) J(p, 0) = J(p, 1) = 0.0;
                    J(n_ext, 0) = 1.0;
                    J(n_ext + 1, 1) = 1.0;
                    continue;
                }
                double drho_dr, drho_dz;
                J(n_ext, 0) = 1.0; J(n_ext, 1) = 0.0;
                J(n_ext + 1, 0) = 0.0; J(n_ext + 1, 1) = 1.0;
                if (!poly) {
                    const double inv_n2 = 1.0 / (r * r + zz * zz);
                    drho_dr = f_px * zz * inv_n2;
                    drho_dz = -f_px * r * inv_n2;
                    J(n_ext + 2, 0) = theta * cx;
                    J(n_ext + 2, 1) = theta * sy;
                } else {
                    double P, dP;
                    horner2(c, nc, rho, &P, &dP);
                    const double iD = 1.0 / (zz - dP * r);
                    drho_dr = P * iD;
                    drho_dz = -rho * iD;
                    J(n_ext + 2, 0) = up; J(n_ext + 2, 1) = 0.0;
                    J(n_ext + 3, 0) = vp; J(n_ext + 3, 1) = 0.0;
                    /* d rho / d b_i = pscale_i r rho^i / D for the powers 0, 2, 3, .., N */
                    const double ku = k * cx + s * sy;
                    double w = r * iD;                  /* r rho^power / D */
                    for (int j = 0; j < npsc; j++) {
                        const double wi = w * psc[j];
                        J(n_ext + 4 + j, 0) = wi * ku;
                        J(n_ext + 4 + j, 1) = wi * sy;
                        w *= j == 0 ? rho * rho : rho;  /* powers 0, 2, 3, .., N */
                    }
                }
                const double q = rho * inv_r, a = drho_dr - q;
                /* d uv / d Xc: the image-plane rows, then [[k, s], [0, 1]] */
                double JXv[3] = {a * cx * sy, a * sy * sy + q, drho_dz * sy};
                double JXu[3] = {a * cx * cx + q, a * cx * sy, drho_dz * cx};
                for (int m = 0; m < 3; m++) JXu[m] = k * JXu[m] + s * JXv[m];
                const double *JX[2] = {JXu, JXv};
                double dX[3][3];          /* d Xc / d (alpha, beta, phi) = dRcp Y */
                for (int ang = 0; ang < 3; ang++)
                    for (int m = 0; m < 3; m++)
                        dX[ang][m] = dR[ang][3 * m] * Y[0] + dR[ang][3 * m + 1] * Y[1] +
                                     dR[ang][3 * m + 2] * Y[2];
                for (int comp = 0; comp < 2; comp++) {
                    const double *jx = JX[comp];
                    double G[3];          /* d uv / d X_P = JX Rcp */
                    for (int l = 0; l < 3; l++)
                        G[l] = jx[0] * Rcp[l] + jx[1] * Rcp[3 + l] + jx[2] * Rcp[6 + l];
                    double H[3];          /* d uv / d target = G Rpb_i */
                    for (int j = 0; j < 3; j++)
                        H[j] = G[0] * RpbT[j * n + i] + G[1] * RpbT[(3 + j) * n + i] +
                               G[2] * RpbT[(6 + j) * n + i];
                    for (int col = 0; col < o; col++)
                        J(col, comp) = col_target[col] == kk ? H[col_comp[col]] : 0.0;
                    for (int ang = 0; ang < 3; ang++)
                        J(o + ang, comp) = jx[0] * dX[ang][0] + jx[1] * dX[ang][1] + jx[2] * dX[ang][2];
                    for (int m = 0; m < 3; m++) J(o + 3 + m, comp) = correct ? -G[m] : -jx[m];
                }
#undef J
            }
        }
    }
    *n_clamped_out = n_clamped;
    *n_bad_out = n_bad;
    return status;
}

PyDoc_STRVAR(evaluate_doc,
"evaluate(x, z1, n_targets, correct, RpbT, bounds, uv_t, pscale, rho_limit, rho, rho_end, warm,\n"
"         roots_exact, res, J) -> (status, n_clamped, n_bad, rho_end_used)\n\n"
"Residuals into ``res`` (2n) and, when ``J`` is not None, J (2n, P) row-major into ``J`` at ``x``.\n"
"``pscale`` None: the ideal model; else the polynomial model, ``pscale`` (a tuple) = da_i/db_i for\n"
"a0, a2..aN. ``rho`` (n) holds the roots: the warm start when ``warm`` and the result on return\n"
"(``roots_exact``: they are the roots at this ``x`` from the previous call, used as they are).\n"
"``rho_end`` > 0: the end of the first increasing branch of theta(rho) (rays past it are clamped\n"
"to it); <= 0: a warm call certifies theta(rho) increasing up to 1.25 x the previous roots'\n"
"maximum + 1 px (below ``rho_limit``) and uses that while every ray lies below it; otherwise\n"
"the exact branch end is computed (the smallest positive root of P - rho P', at most\n"
"``rho_limit``). ``bounds`` (K + 1 floats): row ranges of the targets. Status: 0.\n\n"
"branch_end(coefficients, rho_limit) -> that exact branch end (for tests).");

/* One entry point's problem and its x, res and J buffers (bufs[0..2]). */
typedef struct {
    problem_t *P;
    buf_t bufs[3];
} call_t;

/* Parse the problem and take the buffers (x read-only or written, J optional or required);
 * returns 0 with an exception set. close_call releases everything either way. */
static int open_call(call_t *C, double z1, int K, int correct, PyObject *oR, PyObject *ob,
                     PyObject *ouv, PyObject *opsc, double rho_limit, PyObject *orho,
                     PyObject *ox, int x_written, PyObject *ores, PyObject *oJ, int need_J) {
    memset(C->bufs, 0, sizeof C->bufs);
    C->P = PyMem_Malloc(sizeof(problem_t));
    if (!C->P) {
        PyErr_NoMemory();
        return 0;
    }
    problem_t *P = C->P;                 /* parse_problem clears P->bufs first */
    if (!parse_problem(P, z1, K, correct, oR, ob, ouv, opsc, rho_limit, orho) ||
        !get_buf(ox, &C->bufs[0], x_written, P->nx, "x") ||
        !get_buf(ores, &C->bufs[1], 1, 2 * P->n, "res") ||
        !get_buf(oJ, &C->bufs[2], 1, (Py_ssize_t)P->nx * 2 * P->n, "J"))
        return 0;
    if (!C->bufs[0].held || !C->bufs[1].held || (need_J && !C->bufs[2].held)) {
        PyErr_SetString(PyExc_ValueError, need_J ? "x, res and J are required"
                                                 : "x and res are required");
        return 0;
    }
    return 1;
}

static void close_call(call_t *C) {
    release(C->bufs, 3);
    if (C->P) {
        release_problem(C->P);
        PyMem_Free(C->P);
        C->P = NULL;
    }
}

static PyObject *evaluate(PyObject *self, PyObject *args) {
    PyObject *ox, *oR, *ob, *ouv, *opsc, *orho, *ores, *oJT;
    double z1, rho_limit, rho_end;
    int K, correct, warm, roots_exact;
    if (!PyArg_ParseTuple(args, "OdipOOOOdOdppOO", &ox, &z1, &K, &correct, &oR, &ob, &ouv, &opsc,
                          &rho_limit, &orho, &rho_end, &warm, &roots_exact, &ores, &oJT))
        return NULL;
    call_t C;
    PyObject *out = NULL;
    if (open_call(&C, z1, K, correct, oR, ob, ouv, opsc, rho_limit, orho, ox, 0, ores, oJT, 0)) {
        double used;
        int ncl, nbad;
        int st = eval_core(C.P, C.bufs[0].b.buf, rho_end, warm, roots_exact, C.bufs[1].b.buf,
                           C.bufs[2].held ? C.bufs[2].b.buf : NULL, &used, &ncl, &nbad);
        out = Py_BuildValue("iiid", st, ncl, nbad, used);
    }
    close_call(&C);
    return out;
}

/* ------------------------------------------------------------------ dense linear algebra */
typedef void (*dsyrk_t)(char *, char *, int *, int *, double *, double *, int *, double *,
                        double *, int *);
typedef void (*dgemv_t)(char *, int *, int *, double *, double *, int *, double *, int *,
                        double *, double *, int *);
static dsyrk_t blas_dsyrk = NULL;      /* scipy's BLAS (scipy.linalg.cython_blas), when found */
static dgemv_t blas_dgemv = NULL;

/* A = J^T J (P x P, full) and g = J^T r for J (m, P) row-major. */
static void normal_equations(const double *J, const double *r, int m, int P, double *A, double *g) {
    if (m == 0 || P == 0) {
        memset(A, 0, sizeof(double) * (size_t)P * P);
        memset(g, 0, sizeof(double) * (size_t)P);
        return;
    }
    if (blas_dsyrk && blas_dgemv) {
        /* J row-major (m, P) is J^T column-major (P, m): A = J^T (J^T)^T, g = J^T r */
        char uplo = 'U', trans = 'N';
        int nn = P, kk = m, lda = P, inc = 1;
        double one = 1.0, zero = 0.0;
        blas_dsyrk(&uplo, &trans, &nn, &kk, &one, (double *)J, &lda, &zero, A, &nn);
        blas_dgemv(&trans, &nn, &kk, &one, (double *)J, &lda, (double *)r, &inc, &zero, g, &inc);
        for (int i = 0; i < P; i++)          /* column-major upper -> both triangles */
            for (int j = i + 1; j < P; j++) A[(long)i * P + j] = A[(long)j * P + i];
        return;
    }
    memset(A, 0, sizeof(double) * (size_t)P * P);
    memset(g, 0, sizeof(double) * (size_t)P);
    for (int row = 0; row < m; row++) {
        const double *jr = J + (long)row * P;
        const double rr = r[row];
        for (int p = 0; p < P; p++) {
            const double v = jr[p];
            if (v == 0.0) continue;
            g[p] += v * rr;
            double *Ap = A + (long)p * P;
            for (int q = p; q < P; q++) Ap[q] += v * jr[q];
        }
    }
    for (int p = 0; p < P; p++)
        for (int q = p + 1; q < P; q++) A[(long)q * P + p] = A[(long)p * P + q];
}

/* In-place Cholesky M = L L^T (lower, row-major); 0 when not positive definite: a pivot
 * <= SINGULAR_PIVOT x the largest diagonal element, or NaN (lm.py's _solve_damped). */
#define SINGULAR_PIVOT 1e-12
static int cholesky(double *M, int P) {
    double dmax = 0.0;
    for (int j = 0; j < P; j++)
        if (M[(long)j * P + j] > dmax) dmax = M[(long)j * P + j];
    for (int j = 0; j < P; j++) {
        double d = M[(long)j * P + j];
        for (int k = 0; k < j; k++) d -= M[(long)j * P + k] * M[(long)j * P + k];
        if (!(d > SINGULAR_PIVOT * dmax)) return 0;
        d = sqrt(d);
        M[(long)j * P + j] = d;
        for (int i = j + 1; i < P; i++) {
            double v = M[(long)i * P + j];
            for (int k = 0; k < j; k++) v -= M[(long)i * P + k] * M[(long)j * P + k];
            M[(long)i * P + j] = v / d;
        }
    }
    return 1;
}

static void forward(const double *L, int P, const double *b, double *y) {   /* L y = b */
    for (int i = 0; i < P; i++) {
        double v = b[i];
        for (int k = 0; k < i; k++) v -= L[(long)i * P + k] * y[k];
        y[i] = v / L[(long)i * P + i];
    }
}

static void backward(const double *L, int P, const double *y, double *x) {  /* L^T x = y */
    for (int i = P - 1; i >= 0; i--) {
        double v = y[i];
        for (int k = i + 1; k < P; k++) v -= L[(long)k * P + i] * x[k];
        x[i] = v / L[(long)i * P + i];
    }
}

static double dot(const double *a, const double *b, int n) {
    double s = 0.0;
    for (int i = 0; i < n; i++) s += a[i] * b[i];
    return s;
}

/* p = -(As + lam I)^-1 gs; the factor in L. 0 when not positive definite or p not finite. */
static int solve_damped(const double *As, const double *gs, double lam, int P, double *L,
                        double *tmp, double *p) {
    memcpy(L, As, sizeof(double) * (size_t)P * P);
    if (lam != 0.0)
        for (int i = 0; i < P; i++) L[(long)i * P + i] += lam;
    if (!cholesky(L, P)) return 0;
    forward(L, P, gs, tmp);
    backward(L, P, tmp, p);
    double sum = 0.0;
    for (int i = 0; i < P; i++) {
        p[i] = -p[i];
        sum += p[i];
    }
    return isfinite(sum);
}

/* ------------------------------------------------------------- Levenberg-Marquardt (lm.py) */
#define ACCEPT_RATIO 1e-4
#define STEP_BOUND_FACTOR 100.0
#define LAMBDA_SEARCH_STEPS 10

typedef struct {
    int P;
    double *As, *gs, *L, *tmp, *p, *best_p, *gn;
    int have_gn;
} lmws_t;

/* Moré's search for lam >= 0 with |p(lam)| ~ delta (lm.py's _lm_step); the step into ws->p. */
static double lm_step(lmws_t *ws, double delta, double lam) {
    const int P = ws->P;
    const double gnorm = sqrt(dot(ws->gs, ws->gs, P));
    if (ws->have_gn && sqrt(dot(ws->gn, ws->gn, P)) <= 1.1 * delta) {
        memcpy(ws->p, ws->gn, sizeof(double) * P);
        return 0.0;                                     /* Gauss-Newton step inside the region */
    }
    double lo = 0.0, hi = gnorm / delta;
    if (lam <= 0.0) lam = 1e-3 * hi;
    int have_best = 0;
    double best_lam = 0.0;
    for (int it = 0; it < LAMBDA_SEARCH_STEPS; it++) {
        if (!(lo < lam && lam < hi)) {
            double gm = sqrt(lo * hi);
            lam = 1e-3 * hi > gm ? 1e-3 * hi : gm;
        }
        if (!solve_damped(ws->As, ws->gs, lam, P, ws->L, ws->tmp, ws->p)) {
            lo = lam;                                   /* not positive definite: more damping */
            continue;
        }
        const double pn = sqrt(dot(ws->p, ws->p, P));
        have_best = 1;
        best_lam = lam;
        memcpy(ws->best_p, ws->p, sizeof(double) * P);
        if (fabs(pn - delta) <= 0.1 * delta) break;
        if (pn > delta) lo = lo > lam ? lo : lam;
        else hi = hi < lam ? hi : lam;
        forward(ws->L, P, ws->p, ws->tmp);              /* q = L^-1 p */
        const double qn2 = dot(ws->tmp, ws->tmp, P);
        lam = lam + (pn * pn / qn2) * (pn - delta) / delta;
    }
    if (!have_best) {
        lam = hi > 0 ? hi : 1.0;
        for (int it = 0; it < 64; it++, lam *= 10.0)
            if (solve_damped(ws->As, ws->gs, lam, P, ws->L, ws->tmp, ws->p)) return lam;
        /* never positive definite (not reached with a finite J^T J): steepest descent to the
         * region's boundary */
        for (int i = 0; i < P; i++) ws->p[i] = gnorm > 0 ? -ws->gs[i] * (delta / gnorm) : 0.0;
        return lam;
    }
    memcpy(ws->p, ws->best_p, sizeof(double) * P);
    return best_lam;
}

typedef struct {
    const problem_t *P;
    int warm;
    double rho_end;                /* branch end of the latest evaluation */
    int n_clamped, n_bad;
} evalctx_t;

/* Residuals (and J) at x with the warm-start rules of _Problem._evaluate_c. ``same``: J right
 * after the residual at this x (its roots and branch end are reused). */
static void lm_eval(evalctx_t *E, const double *x, double *res, double *J, int same) {
    double used;
    eval_core(E->P, x, same ? E->rho_end : -1.0, same ? 1 : E->warm, same, res, J, &used,
              &E->n_clamped, &E->n_bad);
    E->warm = E->P->poly;
    E->rho_end = used;
}

PyDoc_STRVAR(lm_solve_doc,
"lm_solve(x, z1, n_targets, correct, RpbT, bounds, uv_t, pscale, rho_limit, rho, res, J,\n"
"         ftol, xtol, gtol, max_nfev) -> (status, cost, nfev, njev, history, rho_end, j_valid,\n"
"         n_clamped, n_bad)\n\n"
"host.calibration.lm.levenberg_marquardt on this kernel's residuals, all in C: ``x`` (P) is the\n"
"start and receives the solution; ``res`` the residuals there (``rho`` its roots); ``J`` a work\n"
"buffer (2n, P) holding J at the solution when ``j_valid``. ``cost`` is the\n"
"sum of squares; ``history`` the sum of squares at every accepted iterate; ``status`` a key of\n"
"lm.MESSAGES.");

/* The solver's numeric loop (no Python API: lm_solve runs it without the GIL). ``hist`` has room
 * for max_nfev + 1 costs; returns the status (a key of lm.MESSAGES). */
typedef struct {
    const char *status;
    double cost;
    int nfev, njev, j_valid, n_hist;
} lmout_t;

static void lm_run(const problem_t *P, double *x, double *r, double *J, double *mem, double *hist,
                   double ftol, double xtol, double gtol, int max_nfev, evalctx_t *E,
                   lmout_t *out) {
    const int NP = P->nx, m = (int)(2 * P->n);
    double *r_new = mem, *A = r_new + m, *As = A + (size_t)NP * NP, *L = As + (size_t)NP * NP;
    double *g = L + (size_t)NP * NP, *col = g + NP, *diag = col + NP, *x_new = diag + NP;
    lmws_t ws = {NP, As, x_new + NP, L, x_new + 2 * NP, x_new + 3 * NP, x_new + 4 * NP,
                 x_new + 5 * NP, 0};
    const char *status = NULL;
    int nfev = 1, njev = 0, j_valid = 0, n_hist = 0;
    /* the accepted residuals live in ``cur`` (r or r_new), trial ones in the other buffer */
    double *cur = r, *trial = r_new;
    lm_eval(E, x, cur, NULL, 0);
    double cost = dot(cur, cur, m);
    hist[n_hist++] = cost;
    if (!isfinite(cost)) {
        status = "nonfinite";
        goto done;
    }
    int have_diag = 0, have_delta = 0, first = 1;
    double delta = 0.0, lam = 0.0, xnorm = 0.0;
    for (;;) {
        if (cost == 0.0) { status = "zero"; goto done; }
        lm_eval(E, x, cur, J, 1);      /* J right after the residual at x */
        njev++;
        j_valid = 1;
        normal_equations(J, cur, m, NP, A, g);
        double csum = 0.0, gsum = 0.0, gmax = 0.0;
        for (int i = 0; i < NP; i++) {
            col[i] = sqrt(A[(long)i * NP + i]);
            csum += col[i];
            gsum += g[i];
        }
        if (!isfinite(csum + gsum)) { status = "nonfinite"; goto done; }
        for (int i = 0; i < NP; i++) {            /* gtol: MINPACK's cosine (zero columns skip) */
            double q = col[i] > 0.0 ? fabs(g[i]) / col[i] : 0.0;
            if (q > gmax) gmax = q;
        }
        if (gmax <= gtol * sqrt(cost)) { status = "gtol"; goto done; }
        for (int i = 0; i < NP; i++) {
            if (!have_diag) diag[i] = col[i] > 0.0 ? col[i] : 1.0;
            else if (col[i] > diag[i]) diag[i] = col[i];
        }
        have_diag = 1;
        for (int i = 0; i < NP; i++) {
            for (int j = 0; j < NP; j++) As[(long)i * NP + j] = A[(long)i * NP + j] / diag[i] / diag[j];
            ws.gs[i] = g[i] / diag[i];
        }
        xnorm = 0.0;
        for (int i = 0; i < NP; i++) xnorm += (diag[i] * x[i]) * (diag[i] * x[i]);
        xnorm = sqrt(xnorm);
        if (!have_delta) {
            delta = xnorm > 0 ? STEP_BOUND_FACTOR * xnorm : STEP_BOUND_FACTOR;
            have_delta = 1;
        }
        ws.have_gn = solve_damped(As, ws.gs, 0.0, NP, L, ws.tmp, ws.gn);
        for (;;) {        /* trial steps at this iterate until one is accepted or a test is met */
            lam = lm_step(&ws, delta, lam);
            const double *p = ws.p;
            const double pnorm = sqrt(dot(p, p, NP));
            if (first) {
                if (pnorm < delta) delta = pnorm;
                first = 0;
            }
            for (int i = 0; i < NP; i++) x_new[i] = x[i] + p[i] / diag[i];
            lm_eval(E, x_new, trial, NULL, 0);
            nfev++;
            const double cost_new = dot(trial, trial, m);
            double jh2 = 0.0;                                   /* |J h|^2 = p As p */
            for (int i = 0; i < NP; i++) jh2 += p[i] * dot(As + (long)i * NP, p, NP);
            const double lp2 = lam * pnorm * pnorm;
            const double prered = (jh2 + 2.0 * lp2) / cost;
            const double dirder = -(jh2 + lp2) / cost;
            const double actred = isfinite(cost_new) && cost_new < 100.0 * cost
                                  ? 1.0 - cost_new / cost : -1.0;
            const double ratio = prered != 0 ? actred / prered : 0.0;
            if (ratio <= 0.25) {                                /* MINPACK's radius update */
                double temp = actred >= 0 ? 0.5 : 0.5 * dirder / (dirder + 0.5 * actred);
                if (cost_new >= 100.0 * cost || !isfinite(cost_new) || temp < 0.1) temp = 0.1;
                delta = temp * (delta < pnorm / 0.1 ? delta : pnorm / 0.1);
                lam = lam / temp;
            } else if (lam == 0.0 || ratio >= 0.75) {
                delta = pnorm / 0.5;
                lam = 0.5 * lam;
            }
            const int accepted = ratio >= ACCEPT_RATIO;
            if (accepted) {
                memcpy(x, x_new, sizeof(double) * NP);
                double *sw = cur; cur = trial; trial = sw;
                cost = cost_new;
                hist[n_hist++] = cost;          /* <= one per evaluation: room for max_nfev + 1 */
                xnorm = 0.0;
                for (int i = 0; i < NP; i++) xnorm += (diag[i] * x[i]) * (diag[i] * x[i]);
                xnorm = sqrt(xnorm);
                j_valid = 0;
            }
            const int f_conv = fabs(actred) <= ftol && prered <= ftol && 0.5 * ratio <= 1.0;
            const int x_conv = delta <= xtol * xnorm;
            if (f_conv || x_conv || nfev >= max_nfev || delta <= 1e-300) {
                if (!accepted)        /* leave the roots (warm start) and residuals at x; J at x */
                    lm_eval(E, x, cur, NULL, 0);     /* (from the loop's top) is still valid */
                if (f_conv || x_conv)
                    status = f_conv && x_conv ? "ftol+xtol" : (f_conv ? "ftol" : "xtol");
                else if (nfev >= max_nfev) status = "max_nfev";
                else status = "stalled";
                goto done;
            }
            if (accepted) break;
        }
    }
done:
    if (cur != r) memcpy(r, cur, sizeof(double) * m);
    out->status = status;
    out->cost = cost;
    out->nfev = nfev;
    out->njev = njev;
    out->j_valid = j_valid;
    out->n_hist = n_hist;
}

static PyObject *lm_solve(PyObject *self, PyObject *args) {
    PyObject *ox, *oR, *ob, *ouv, *opsc, *orho, *ores, *oJ;
    double z1, rho_limit, ftol, xtol, gtol;
    int K, correct, max_nfev;
    if (!PyArg_ParseTuple(args, "OdipOOOOdOOOdddi", &ox, &z1, &K, &correct, &oR, &ob, &ouv, &opsc,
                          &rho_limit, &orho, &ores, &oJ, &ftol, &xtol, &gtol, &max_nfev))
        return NULL;
    if (max_nfev < 1 || max_nfev > 100000000) {
        PyErr_SetString(PyExc_ValueError, "max_nfev must be in 1 .. 1e8");
        return NULL;
    }
    call_t C;
    PyObject *out = NULL;
    double *mem = NULL, *hist = NULL;
    if (!open_call(&C, z1, K, correct, oR, ob, ouv, opsc, rho_limit, orho, ox, 1, ores, oJ, 1))
        goto finish;
    {
        problem_t *P = C.P;
        buf_t *bufs = C.bufs;
        const size_t NP = (size_t)P->nx, m = 2 * (size_t)P->n;
        /* work memory: r_new (m), A, As, L (P x P), g, col, diag, x_new and the step vectors */
        mem = PyMem_Malloc(sizeof(double) * (m + 3 * NP * NP + 10 * NP));
        hist = PyMem_Malloc(sizeof(double) * ((size_t)max_nfev + 1));
        if (!mem || !hist) {
            PyErr_NoMemory();
            goto finish;
        }
        evalctx_t E = {P, 0, 0.0, 0, 0};
        lmout_t res;
        Py_BEGIN_ALLOW_THREADS            /* the buffers stay exported (not resizable) meanwhile */
        lm_run(P, bufs[0].b.buf, bufs[1].b.buf, bufs[2].b.buf, mem, hist, ftol, xtol, gtol,
               max_nfev, &E, &res);
        Py_END_ALLOW_THREADS
        PyObject *history = PyList_New(res.n_hist);
        if (!history) goto finish;
        for (int i = 0; i < res.n_hist; i++) {
            PyObject *v = PyFloat_FromDouble(hist[i]);
            if (!v) {
                Py_DECREF(history);
                goto finish;
            }
            PyList_SET_ITEM(history, i, v);
        }
        out = Py_BuildValue("sdiiNdiii", res.status, res.cost, res.nfev, res.njev, history,
                            E.rho_end, res.j_valid, E.n_clamped, E.n_bad);
    }
finish:
    PyMem_Free(hist);
    PyMem_Free(mem);
    close_call(&C);
    return out;
}

PyDoc_STRVAR(normal_doc, "normal(J, r, A, g): A = J^T J and g = J^T r for J (m, P) row-major (the\n"
"normal equations of lm_solve, exposed for tests).");

static PyObject *normal(PyObject *self, PyObject *args) {
    PyObject *oJ, *or_, *oA, *og;
    if (!PyArg_ParseTuple(args, "OOOO", &oJ, &or_, &oA, &og)) return NULL;
    buf_t b[4];
    memset(b, 0, sizeof b);
    Py_buffer rb;
    if (PyObject_GetBuffer(or_, &rb, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return NULL;
    Py_ssize_t m = rb.len / 8;
    PyBuffer_Release(&rb);
    Py_buffer gb;
    if (PyObject_GetBuffer(og, &gb, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return NULL;
    Py_ssize_t P = gb.len / 8;
    PyBuffer_Release(&gb);
    PyObject *out = NULL;
    if (get_buf(oJ, &b[0], 0, m * P, "J") && get_buf(or_, &b[1], 0, m, "r") &&
        get_buf(oA, &b[2], 1, P * P, "A") && get_buf(og, &b[3], 1, P, "g") && b[0].held &&
        b[1].held && b[2].held && b[3].held) {
        normal_equations(b[0].b.buf, b[1].b.buf, (int)m, (int)P, b[2].b.buf, b[3].b.buf);
        out = Py_None;
        Py_INCREF(out);
    } else if (!PyErr_Occurred()) {
        PyErr_SetString(PyExc_ValueError, "J, r, A and g are required");
    }
    release(b, 4);
    return out;
}

static PyObject *branch_end_py(PyObject *self, PyObject *args) {
    PyObject *oc;
    double rho_limit;
    if (!PyArg_ParseTuple(args, "Od", &oc, &rho_limit)) return NULL;
    PyObject *seq = PySequence_Fast(oc, "coefficients must be a sequence");
    if (!seq) return NULL;
    int nc = (int)PySequence_Fast_GET_SIZE(seq);
    if (nc < 1 || nc > MAX_COEF) {
        Py_DECREF(seq);
        PyErr_SetString(PyExc_ValueError, "1 to 32 coefficients");
        return NULL;
    }
    double c[MAX_COEF];
    for (int i = 0; i < nc; i++) c[i] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(seq, i));
    Py_DECREF(seq);
    if (PyErr_Occurred()) return NULL;
    return PyFloat_FromDouble(branch_end_c(c, nc, rho_limit));
}

static PyMethodDef methods[] = {
    {"branch_end", branch_end_py, METH_VARARGS, "branch_end(coefficients, rho_limit) -> float"},
    {"normal", normal, METH_VARARGS, normal_doc},
    {"evaluate", evaluate, METH_VARARGS, evaluate_doc},
    {"lm_solve", lm_solve, METH_VARARGS, lm_solve_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_kernel",
    "Compiled residual, Jacobian and Levenberg-Marquardt of the calibration estimator (see\n"
    "_kernel.c).", -1, methods, NULL, NULL, NULL, NULL,
};

/* scipy's BLAS through its Cython capsules (no link-time dependency); loops when absent */
/* The capsule's function only when its signature is exactly the LP64 (int *) one our typedefs
 * declare: an ILP64 scipy build (64-bit BLAS integers) gets the plain loops instead. */
#define CY_D "__pyx_t_5scipy_6linalg_11cython_blas_d *"
static const char *DSYRK_SIG = "void (char *, char *, int *, int *, " CY_D ", " CY_D ", int *, "
                               CY_D ", " CY_D ", int *)";
static const char *DGEMV_SIG = "void (char *, int *, int *, " CY_D ", " CY_D ", int *, " CY_D
                               ", int *, " CY_D ", " CY_D ", int *)";

static void *capsule_fn(PyObject *capi, const char *name, const char *signature) {
    PyObject *cap = PyDict_GetItemString(capi, name);
    if (!cap || !PyCapsule_CheckExact(cap)) return NULL;
    const char *sig = PyCapsule_GetName(cap);
    if (!sig || strcmp(sig, signature) != 0) {
        PyErr_Clear();
        return NULL;
    }
    void *fnp = PyCapsule_GetPointer(cap, sig);
    if (!fnp) PyErr_Clear();
    return fnp;
}

PyMODINIT_FUNC PyInit__kernel(void) {
    PyObject *m = PyModule_Create(&module);
    if (!m) return NULL;
    /* IRHS_KERNEL_NO_BLAS=1: the plain loops (tests run both) */
    const char *no_blas = getenv("IRHS_KERNEL_NO_BLAS");
    PyObject *blas = (no_blas && no_blas[0] == '1') ? NULL
                     : PyImport_ImportModule("scipy.linalg.cython_blas");
    if (blas) {
        PyObject *capi = PyObject_GetAttrString(blas, "__pyx_capi__");
        if (capi && PyDict_Check(capi)) {
            blas_dsyrk = (dsyrk_t)capsule_fn(capi, "dsyrk", DSYRK_SIG);
            blas_dgemv = (dgemv_t)capsule_fn(capi, "dgemv", DGEMV_SIG);
        }
        Py_XDECREF(capi);
        Py_DECREF(blas);
    }
    PyErr_Clear();
    if (PyModule_AddIntConstant(m, "scipy_blas", blas_dsyrk != NULL && blas_dgemv != NULL) < 0 ||
        PyModule_AddStringConstant(m, "source_sha256", KERNEL_SOURCE_SHA256) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
