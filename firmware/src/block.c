/* Parameter block v1: encode, decode, and the commit checks (PROTOCOL.md sections 1 and 6). */
#include "irhs_fw.h"
#include "le.h"

#include <math.h>
#include <string.h>

static const uint8_t MAGIC[4] = {'I', 'R', 'H', 'P'};

size_t irhs_block_encode(const irhs_block_t *b, uint8_t *out, size_t cap)
{
    size_t len, m, i;
    if (b == NULL || out == NULL || b->order < 1 || b->order > IRHS_ORDER_MAX)
        return 0;
    len = IRHS_BLOCK_LEN(b->order);
    if (cap < len)
        return 0;
    m = 64u + 8u * b->order;
    memcpy(out, MAGIC, 4);
    put_u16(out + 4, 1);
    put_u16(out + 6, (uint16_t)len);
    memcpy(out + 8, b->serial, IRHS_SERIAL_LEN);
    out[24] = b->model_type;
    out[25] = b->order;
    put_u16(out + 26, b->width_px);
    put_u16(out + 28, b->height_px);
    put_u16(out + 30, b->reserved);
    put_f64(out + 32, b->u0_px);
    put_f64(out + 40, b->v0_px);
    put_f64(out + 48, b->k);
    put_f64(out + 56, b->s);
    for (i = 0; i < b->order; i++)
        put_f64(out + 64 + 8 * i, b->a[i]);
    put_u64(out + m, (uint64_t)b->calib_time_unix_s);
    memcpy(out + m + 8, b->station_id, 16);
    memcpy(out + m + 24, b->run_id, 32);
    put_f64(out + m + 56, b->mre_px);
    memcpy(out + m + 64, b->station_sw_version, 16);
    put_u32(out + m + 80, irhs_crc32(0, out, m + 80));
    return len;
}

int irhs_block_decode(const uint8_t *buf, size_t len, irhs_block_t *b)
{
    size_t m, i, n;
    if (buf == NULL || b == NULL || len < 8 || len > IRHS_BLOCK_MAX)
        return IRHS_R_BAD_LENGTH;
    if (memcmp(buf, MAGIC, 4) != 0)
        return IRHS_R_BAD_MAGIC;
    if (get_u16(buf + 4) != 1)
        return IRHS_R_BAD_VERSION;
    if (len < 26)
        return IRHS_R_BAD_LENGTH;
    n = buf[25];
    if (n < 1 || n > IRHS_ORDER_MAX)
        return IRHS_R_BAD_ORDER;
    if (get_u16(buf + 6) != len || len != IRHS_BLOCK_LEN(n))
        return IRHS_R_BAD_LENGTH;
    m = 64u + 8u * n;
    if (get_u32(buf + m + 80) != irhs_crc32(0, buf, m + 80))
        return IRHS_R_BAD_CRC;
    if (buf[24] != IRHS_MODEL_SCARAMUZZA)
        return IRHS_R_BAD_MODEL;
    memset(b, 0, sizeof *b);
    memcpy(b->serial, buf + 8, IRHS_SERIAL_LEN);
    b->model_type = buf[24];
    b->order = (uint8_t)n;
    b->width_px = get_u16(buf + 26);
    b->height_px = get_u16(buf + 28);
    b->reserved = get_u16(buf + 30);
    b->u0_px = get_f64(buf + 32);
    b->v0_px = get_f64(buf + 40);
    b->k = get_f64(buf + 48);
    b->s = get_f64(buf + 56);
    for (i = 0; i < n; i++)
        b->a[i] = get_f64(buf + 64 + 8 * i);
    b->calib_time_unix_s = (int64_t)get_u64(buf + m);
    memcpy(b->station_id, buf + m + 8, 16);
    memcpy(b->run_id, buf + m + 24, 32);
    b->mre_px = get_f64(buf + m + 56);
    memcpy(b->station_sw_version, buf + m + 64, 16);
    b->crc32 = get_u32(buf + m + 80);
    return IRHS_R_OK;
}

/* ASCII 0x20..0x7E, then NULs only. */
static int string_ok(const char *f, size_t n, int nonempty)
{
    size_t i = 0;
    while (i < n && f[i] != '\0') {
        unsigned char c = (unsigned char)f[i];
        if (c < 0x20 || c > 0x7E)
            return 0;
        i++;
    }
    if (nonempty && i == 0)
        return 0;
    for (; i < n; i++)
        if (f[i] != '\0')
            return 0;
    return 1;
}

static int in_range(double x, double lo, double hi) { return isfinite(x) && x >= lo && x <= hi; }

static double poly_p(const irhs_block_t *b, double rho)
{
    /* P(rho) = a0 + a2 rho^2 + ... + aN rho^N (Horner over the full polynomial) */
    double acc = 0.0;
    unsigned d;
    for (d = b->order; d >= 2; d--)
        acc = acc * rho + b->a[d - 1];
    acc = acc * rho;          /* the a1 = 0 term */
    return acc * rho + b->a[0];
}

int irhs_block_check(const irhs_block_t *b, const char serial[IRHS_SERIAL_LEN], uint16_t width_px,
                     uint16_t height_px)
{
    unsigned i;
    double rho_corner = 0.0, prev;
    static const double cu[2] = {-0.5, 0.5}, cv[2] = {-0.5, 0.5};
    if (memcmp(b->serial, serial, IRHS_SERIAL_LEN) != 0)
        return IRHS_R_WRONG_SERIAL;
    if (b->width_px != width_px || b->height_px != height_px)
        return IRHS_R_WRONG_IMAGE;
    if (b->reserved != 0 || !in_range(b->u0_px, 0.0, (double)width_px - 1.0) ||
        !in_range(b->v0_px, 0.0, (double)height_px - 1.0) || !in_range(b->k, 0.5, 2.0) ||
        !in_range(b->s, -0.5, 0.5) || !in_range(b->a[0], 1.0, 10000.0) ||
        !in_range(b->mre_px, 0.0, 100.0) || b->calib_time_unix_s < 0)
        return IRHS_R_RANGE;
    for (i = 1; i < b->order; i++)
        if (!isfinite(b->a[i]))
            return IRHS_R_RANGE;
    if (!string_ok(b->serial, IRHS_SERIAL_LEN, 1) || !string_ok(b->station_id, 16, 0) ||
        !string_ok(b->run_id, 32, 0) || !string_ok(b->station_sw_version, 16, 0))
        return IRHS_R_BAD_STRING;
    /* shape: theta(rho) strictly increasing on [0, rho_corner] */
    for (i = 0; i < 4; i++) {
        double u = (i & 1u) ? (double)width_px + cu[1] - 1.0 : cu[0];
        double v = (i & 2u) ? (double)height_px + cv[1] - 1.0 : cv[0];
        double vp = v - b->v0_px;
        double up = (u - b->u0_px - b->s * vp) / b->k;
        double r = sqrt(up * up + vp * vp);
        if (r > rho_corner)
            rho_corner = r;
    }
    prev = -1.0;
    for (i = 0; i < IRHS_SHAPE_SAMPLES; i++) {
        double rho = rho_corner * (double)i / (double)(IRHS_SHAPE_SAMPLES - 1u);
        double th = atan2(rho, poly_p(b, rho));
        if (!isfinite(th) || th <= prev)
            return IRHS_R_SHAPE;
        prev = th;
    }
    return IRHS_R_OK;
}

int irhs_block_validate(const uint8_t *buf, size_t len, const char serial[IRHS_SERIAL_LEN],
                        uint16_t width_px, uint16_t height_px, irhs_block_t *out)
{
    irhs_block_t tmp;
    irhs_block_t *b = out != NULL ? out : &tmp;
    int r = irhs_block_decode(buf, len, b);
    if (r != IRHS_R_OK)
        return r;
    return irhs_block_check(b, serial, width_px, height_px);
}
