/* On-board camera model: Scaramuzza polynomial with the paper's affine (Eqs. 11-12), the same
 * maths as host/calibration/models.py ScaramuzzaModel. irhs_real is float or double (IRHS_REAL_FLOAT). */
#include "irhs_fw.h"

#include <math.h>

#ifdef IRHS_REAL_FLOAT
#define R_SQRT sqrtf
#define R_ATAN2 atan2f
#define R_FABS fabsf
#define R_TOL 1e-4f
#define R_NAN ((float)NAN)
#else
#define R_SQRT sqrt
#define R_ATAN2 atan2
#define R_FABS fabs
#define R_TOL 1e-7
#define R_NAN ((double)NAN)
#endif
#define R(x) ((irhs_real)(x))
#define NEWTON_MAX 12

static irhs_real poly(const irhs_model_t *m, irhs_real rho)
{
    irhs_real acc = m->p[m->degree];
    unsigned d;
    for (d = m->degree; d > 0; d--)
        acc = acc * rho + m->p[d - 1];
    return acc;
}

static irhs_real dpoly(const irhs_model_t *m, irhs_real rho)
{
    irhs_real acc = R(m->degree) * m->p[m->degree];
    unsigned d;
    for (d = m->degree - 1u; d > 0; d--)
        acc = acc * rho + R(d) * m->p[d];
    return acc;
}

int irhs_model_init(irhs_model_t *m, const irhs_block_t *b)
{
    unsigned i, d;
    irhs_real rho_max;
    if (m == NULL || b == NULL || b->order < 1 || b->order > IRHS_ORDER_MAX || b->k == 0.0)
        return IRHS_ERR_ARG;
    m->u0 = R(b->u0_px);
    m->v0 = R(b->v0_px);
    m->k = R(b->k);
    m->s = R(b->s);
    for (d = 0; d <= IRHS_ORDER_MAX; d++)
        m->p[d] = R(0);
    m->p[0] = R(b->a[0]);
    for (d = 2; d <= b->order; d++)
        m->p[d] = R(b->a[d - 1]);
    m->degree = b->order;
    /* theta(rho) on [0, 4 * image diagonal], kept up to the first non-increase (as the Python LUT) */
    rho_max = R(4.0 * sqrt((double)b->width_px * b->width_px + (double)b->height_px * b->height_px));
    m->lut_rho[0] = R(0);
    m->lut_theta[0] = R_ATAN2(R(0), poly(m, R(0)));
    m->lut_n = 1;
    for (i = 1; i < IRHS_LUT_N; i++) {
        irhs_real rho = rho_max * R(i) / R(IRHS_LUT_N - 1u);
        irhs_real th = R_ATAN2(rho, poly(m, rho));
        if (!(th > m->lut_theta[i - 1]))
            break;
        m->lut_rho[i] = rho;
        m->lut_theta[i] = th;
        m->lut_n = i + 1u;
    }
    return IRHS_OK;
}

void irhs_cam2world(const irhs_model_t *m, irhs_real u, irhs_real v, irhs_real xyz[3])
{
    irhs_real vp = v - m->v0;
    irhs_real up = (u - m->u0 - m->s * vp) / m->k;
    irhs_real rho2 = up * up + vp * vp;
    irhs_real z = poly(m, R_SQRT(rho2));
    irhs_real n = R_SQRT(rho2 + z * z);
    xyz[0] = up / n;
    xyz[1] = vp / n;
    xyz[2] = z / n;
}

int irhs_world2cam(const irhs_model_t *m, const irhs_real xyz[3], irhs_real uv[2])
{
    irhs_real x = xyz[0], y = xyz[1], z = xyz[2];
    irhs_real r = R_SQRT(x * x + y * y);
    irhs_real n = R_SQRT(r * r + z * z);
    irhs_real theta, c, s, lo, hi, rho, cphi, sphi, up, vp;
    unsigned a, b, it;
    uv[0] = R_NAN;
    uv[1] = R_NAN;
    if (!(n > R(0)) || !isfinite(n))
        return IRHS_ERR_NOIMG;
    theta = R_ATAN2(r, z);
    if (!(theta <= m->lut_theta[m->lut_n - 1u]))
        return IRHS_ERR_NOIMG;
    c = z / n;
    s = r / n;
    if (m->lut_n < 2u || r == R(0)) {
        rho = R(0);
    } else {
        /* bracket: lut_theta[a] <= theta <= lut_theta[b], b = a + 1 */
        a = 0;
        b = m->lut_n - 1u;
        while (b - a > 1u) {
            unsigned mid = (a + b) / 2u;
            if (m->lut_theta[mid] <= theta)
                a = mid;
            else
                b = mid;
        }
        lo = m->lut_rho[a];
        hi = m->lut_rho[b];
        rho = lo + (hi - lo) * (theta - m->lut_theta[a]) / (m->lut_theta[b] - m->lut_theta[a]);
        /* safeguarded Newton on F(rho) = rho cos(theta) - P(rho) sin(theta), increasing in rho.
         * Convergence is quadratic (error after a step d ~ |F''/2F'| d^2 ~ 1e-3 d^2 px), so a step
         * below R_TOL (1 + rho) is the last one needed: its result is exact to ~1e-14 px (double). */
        for (it = 0; it < NEWTON_MAX; it++) {
            irhs_real f = rho * c - poly(m, rho) * s;
            irhs_real df = c - dpoly(m, rho) * s;
            irhs_real next;
            if (f < R(0))
                lo = rho;
            else
                hi = rho;
            next = rho - f / df;
            if (!(next >= lo && next <= hi))
                next = R(0.5) * (lo + hi);
            if (R_FABS(next - rho) <= R_TOL * (R(1) + rho)) {
                rho = next;
                break;
            }
            rho = next;
        }
    }
    cphi = r > R(0) ? x / r : R(1);
    sphi = r > R(0) ? y / r : R(0);
    up = rho * cphi;
    vp = rho * sphi;
    uv[0] = m->k * up + m->s * vp + m->u0;
    uv[1] = vp + m->v0;
    return IRHS_OK;
}
