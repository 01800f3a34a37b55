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
#include <string.h>

#define MAX_COEF 32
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
        /* no bracket (a0 <= 0: not a camera model; happens only far from a solution): plain
         * Newton from the start, as the numpy reference, so both give the same residuals */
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

PyDoc_STRVAR(evaluate_doc,
"evaluate(x, z1, n_targets, correct, RpbT, bounds, uv_t, pscale, rho_limit, rho_end, rho, warm,\n"
"         roots_exact, res, J) -> (status, n_clamped, n_bad, rho_end_used)\n\n"
"Residuals into ``res`` (2n) and, when ``J`` is not None, J (2n, P) row-major into ``J`` at ``x``.\n"
"``pscale`` None: the ideal model; else the polynomial model, ``pscale`` (a tuple) = da_i/db_i for\n"
"a0, a2..aN. ``rho`` (n) holds the roots: the warm start when ``warm`` and the result on return\n"
"(``roots_exact``: they are the roots at this ``x`` from the previous call, used as they are).\n"
"``rho_end`` > 0: the end of the first increasing branch of theta(rho) (rays past it are clamped\n"
"to it); <= 0: a warm call certifies theta(rho) increasing up to 1.25 x the previous roots'\n"
"maximum + 1 px (below ``rho_limit``) and uses that; status 2 when it cannot (or the call is\n"
"cold), status 1 when a ray lies past it: nothing is written then, call again with the exact\n"
"branch end. ``bounds`` (K + 1 floats): row ranges of the targets. Status 0: done.");

static PyObject *evaluate(PyObject *self, PyObject *args) {
    PyObject *ox, *oR, *ob, *ouv, *opsc, *orho, *ores, *oJT;
    double z1, rho_limit, rho_end;
    int K, correct, warm, roots_exact;
    if (!PyArg_ParseTuple(args, "OdipOOOOddOppOO", &ox, &z1, &K, &correct, &oR, &ob, &ouv, &opsc,
                          &rho_limit, &rho_end, &orho, &warm, &roots_exact, &ores, &oJT))
        return NULL;
    roots_exact = roots_exact && warm && rho_end > 0.0;
    if (K < 1 || K > 1000) {
        PyErr_SetString(PyExc_ValueError, "n_targets out of range");
        return NULL;
    }
    int poly = opsc != Py_None;
    double c[MAX_COEF], psc[MAX_COEF];
    int nc = 0, npsc = 0;
    if (poly) {
        PyObject *seq = PySequence_Fast(opsc, "pscale must be a sequence");
        if (!seq) return NULL;
        npsc = (int)PySequence_Fast_GET_SIZE(seq);
        if (npsc < 1 || npsc > MAX_COEF - 1) {
            Py_DECREF(seq);
            PyErr_SetString(PyExc_ValueError, "pscale: 1 to 31 coefficients");
            return NULL;
        }
        for (int i = 0; i < npsc; i++) psc[i] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(seq, i));
        Py_DECREF(seq);
        if (PyErr_Occurred()) return NULL;
        nc = npsc + 1;                                 /* a0, 0, a2..aN */
    }
    const int n_ext = 3 * K - 1 + 6;
    const int n_int = poly ? 4 + npsc : 3;             /* u0 v0 k s b0 b2..bN  /  u0 v0 f */
    const int nx = n_ext + n_int;
    buf_t bufs[7];
    memset(bufs, 0, sizeof bufs);
    Py_buffer uvb;
    if (PyObject_GetBuffer(ouv, &uvb, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return NULL;
    Py_ssize_t n = uvb.len / 16;
    PyBuffer_Release(&uvb);
    if (!get_buf(ox, &bufs[0], 0, nx, "x") || !get_buf(oR, &bufs[1], 0, 9 * n, "RpbT") ||
        !get_buf(ob, &bufs[2], 0, K + 1, "bounds") || !get_buf(ouv, &bufs[3], 0, 2 * n, "uv_t") ||
        !get_buf(orho, &bufs[4], 1, n, "rho") || !get_buf(ores, &bufs[5], 1, 2 * n, "res") ||
        !get_buf(oJT, &bufs[6], 1, (Py_ssize_t)nx * 2 * n, "JT")) {
        release(bufs, 7);
        return NULL;
    }
    const double *x = bufs[0].b.buf, *RpbT = bufs[1].b.buf, *bnd = bufs[2].b.buf,
                 *uv = bufs[3].b.buf;
    double *rho_buf = bufs[4].b.buf, *res = bufs[5].b.buf;
    double *JT = bufs[6].held ? bufs[6].b.buf : NULL;

    const int o = 3 * K - 1;
    double tg[3 * 1000];
    for (int f = 0, col = 0; f < 3 * K; f++) tg[f] = (f == 2) ? z1 : x[col++];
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
    if (poly) {
        c[0] = ip[4] * psc[0];
        c[1] = 0.0;
        for (int j = 1; j < npsc; j++) c[j + 1] = ip[4 + j] * psc[j];
        if (!(rho_end > 0.0)) {                 /* certify a bound from the previous roots */
            double rmax = 0.0;
            for (Py_ssize_t i = 0; i < n; i++) if (rho_buf[i] > rmax) rmax = rho_buf[i];
            double rho_hi = 1.25 * rmax + 1.0;
            if (!warm || !(rho_hi < rho_limit) || !increasing_up_to(c, nc, rho_hi)) {
                release(bufs, 7);
                return Py_BuildValue("iiid", 2, 0, 0, 0.0);
            }
            rho_end = rho_hi;
            exact = 0;
        }
        double P_end, dP_end;
        horner2(c, nc, rho_end, &P_end, &dP_end);
        th_end = atan2(rho_end, P_end);
    }
    const double tol = 1e-13 * (1.0 + rho_end);
    const double sin_end = poly ? sin(th_end) : 1.0, cos_end = poly ? cos(th_end) : -1.0;
    int col_target[3 * 1000], col_comp[3 * 1000];   /* free target column -> (target, x/y/z) */
    for (int f = 0, col = 0; f < 3 * K; f++) {
        if (f == 2) continue;
        col_target[col] = f / 3;
        col_comp[col++] = f % 3;
    }

    /* bounds -> target of each row */
    long bounds[1001];
    for (int kk = 0; kk <= K; kk++) bounds[kk] = (long)bnd[kk];
    if (bounds[0] != 0 || bounds[K] != n) {
        release(bufs, 7);
        PyErr_SetString(PyExc_ValueError, "bounds must cover the rows");
        return NULL;
    }

    int status = 0, n_clamped = 0, n_bad = 0;
    for (int pass = (poly && !exact) ? 0 : 1; pass < 2; pass++) {
        for (int kk = 0; kk < K; kk++) {
            const double *tk = tg + 3 * kk;
            for (long i = bounds[kk]; i < bounds[kk + 1]; i++) {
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
                const double r = sqrt(xx * xx + yy * yy);
                /* theta <= th_end  <=>  sin(th_end - theta) >= 0 (both in [0, pi]) */
                const int inside = zz * sin_end - r * cos_end >= 0.0;
                if (pass == 0) {
                    if (!inside) { status = 1; goto done; }
                    continue;
                }
                /* theta: the ideal model (kept in rho for the Jacobian at the same x), cold start */
                double theta = 0.0;
                if (!poly && roots_exact) theta = rho_buf[i];
                else if (!poly || !warm) theta = atan2(r, zz);
                const double inv_r = 1.0 / (r > 1e-300 ? r : 1e-300);
                const double cx = xx * inv_r, sy = yy * inv_r;
                double rho;
                int ok = 1;
                if (!poly) {
                    rho = f_px * theta;
                    rho_buf[i] = theta;
                } else if (inside) {
                    double start = warm ? rho_buf[i] : (th_end > 0 ? rho_end * theta / th_end : 0.0);
                    rho = roots_exact ? start : solve_root(c, nc, zz, r, start, rho_end, tol);
                } else {
                    rho = rho_end;
                    ok = 0;
                    n_clamped++;
                }
                if (poly) rho_buf[i] = rho;
                const double up = rho * cx, vp = rho * sy;
                double ru = k * up + s * vp + u0 - uv[i];
                double rv = vp + v0 - uv[n + i];
                int bad = !(isfinite(ru) && isfinite(rv));
                if (bad) {     /* keep residuals finite (never happens near a solution) */
                    ru = 1e3 + u0 - uv[i];
                    rv = 1e3 + v0 - uv[n + i];
                    n_bad++;
                }
                res[i] = ru;
                res[n + i] = rv;
                (void)ok;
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
done:
    release(bufs, 7);
    return Py_BuildValue("iiid", status, n_clamped, n_bad, rho_end);
}

static PyMethodDef methods[] = {
    {"evaluate", evaluate, METH_VARARGS, evaluate_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_kernel",
    "Compiled residual and Jacobian of the calibration estimator (see _kernel.c).", -1, methods,
};

PyMODINIT_FUNC PyInit__kernel(void) { return PyModule_Create(&module); }
