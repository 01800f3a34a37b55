/* Golden vectors from the Python model (firmware/tests/golden/vectors_v1.txt): the block codec gives
 * the same bytes as host/paramblock.py; every refused block gets its reason code; cam2world and
 * world2cam agree with ScaramuzzaModel to 1e-9 px (double build) or 1e-3 px (float build). */
#include "testutil.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

#ifdef IRHS_REAL_FLOAT
#define TOL_PX 1e-3
#define BUILD "float"
#else
#define TOL_PX 1e-9
#define BUILD "double"
#endif

static int same_block_fields(const irhs_block_t *a, const irhs_block_t *b)
{
    unsigned i;
    int ok = memcmp(a->serial, b->serial, 16) == 0 && a->model_type == b->model_type &&
             a->order == b->order && a->width_px == b->width_px && a->height_px == b->height_px &&
             a->u0_px == b->u0_px && a->v0_px == b->v0_px && a->k == b->k && a->s == b->s &&
             a->calib_time_unix_s == b->calib_time_unix_s && a->mre_px == b->mre_px &&
             memcmp(a->station_id, b->station_id, 16) == 0 && memcmp(a->run_id, b->run_id, 32) == 0 &&
             memcmp(a->station_sw_version, b->station_sw_version, 16) == 0;
    for (i = 0; i < a->order && ok; i++)
        ok = a->a[i] == b->a[i];
    return ok;
}

int main(int argc, char **argv)
{
    g_case_t *cases;
    int nc, ci;
    double worst_c2w = 0.0, worst_w2c = 0.0, worst_rt = 0.0, max_theta = 0.0;
    long n_c2w = 0, n_w2c = 0, n_nan = 0, n_bad = 0;
    if (argc < 2) {
        fprintf(stderr, "usage: %s vectors_v1.txt\n", argv[0]);
        return 2;
    }
    nc = golden_load(argv[1], &cases);
    CHECK(nc >= 3, "at least 3 cases, got %d", nc);
    for (ci = 0; ci < nc; ci++) {
        g_case_t *c = &cases[ci];
        irhs_block_t dec;
        irhs_model_t m;
        uint8_t enc[IRHS_BLOCK_MAX];
        size_t i, len;
        int r;

        /* codec: C decode(Python bytes) == fields; C encode(fields) == Python bytes */
        r = irhs_block_decode(c->block, c->block_len, &dec);
        CHECK(r == IRHS_R_OK, "%s: decode -> reason %d", c->name, r);
        CHECK(same_block_fields(&dec, &c->blk), "%s: decoded fields differ from the case line", c->name);
        len = irhs_block_encode(&c->blk, enc, sizeof enc);
        CHECK(len == c->block_len && memcmp(enc, c->block, len) == 0, "%s: C encoding differs", c->name);
        CHECK(irhs_block_encode(&c->blk, enc, len - 1) == 0, "%s: encode into a short buffer", c->name);
        r = irhs_block_validate(c->block, c->block_len, c->serial, 384, 288, NULL);
        CHECK(r == IRHS_R_OK, "%s: validate -> reason %d", c->name, r);
        for (i = 0; i < c->n_bad; i++) {
            r = irhs_block_validate(c->bad[i].data, c->bad[i].len, c->serial, 384, 288, NULL);
            CHECK(r == c->bad[i].code, "%s: bad block %s -> reason 0x%02x, want 0x%02x", c->name,
                  c->bad[i].what, r, c->bad[i].code);
            n_bad++;
        }

        /* camera model */
        CHECK(irhs_model_init(&m, &dec) == IRHS_OK, "%s: model init", c->name);
        for (i = 0; i < c->n_c2w; i++) {
            const g_c2w_t *p = &c->c2w[i];
            irhs_real xyz[3], uv[2];
            double e, px;
            irhs_cam2world(&m, (irhs_real)p->u, (irhs_real)p->v, xyz);
            e = sqrt(((double)xyz[0] - p->x) * ((double)xyz[0] - p->x) +
                     ((double)xyz[1] - p->y) * ((double)xyz[1] - p->y) +
                     ((double)xyz[2] - p->z) * ((double)xyz[2] - p->z));
            px = e * p->scale;               /* ray error (rad, small) -> pixels */
            CHECK(px <= TOL_PX, "%s: cam2world(%g, %g) off by %.3g px", c->name, p->u, p->v, px);
            if (px > worst_c2w)
                worst_c2w = px;
            /* round trip through the C world2cam */
            r = irhs_world2cam(&m, xyz, uv);
            CHECK(r == IRHS_OK, "%s: world2cam(cam2world(%g, %g)) failed", c->name, p->u, p->v);
            px = hypot((double)uv[0] - p->u, (double)uv[1] - p->v);
            if (px > worst_rt)
                worst_rt = px;
            n_c2w++;
        }
        for (i = 0; i < c->n_w2c; i++) {
            const g_w2c_t *p = &c->w2c[i];
            irhs_real xyz[3], uv[2];
            xyz[0] = (irhs_real)p->x;
            xyz[1] = (irhs_real)p->y;
            xyz[2] = (irhs_real)p->z;
            r = irhs_world2cam(&m, xyz, uv);
            if (isnan(p->u)) {
                CHECK(r == IRHS_ERR_NOIMG && isnan(uv[0]) && isnan(uv[1]),
                      "%s: world2cam(%g, %g, %g) should have no image", c->name, p->x, p->y, p->z);
                n_nan++;
            } else {
                double px = hypot((double)uv[0] - p->u, (double)uv[1] - p->v);
                CHECK(r == IRHS_OK && px <= TOL_PX, "%s: world2cam theta %.6g deg off by %.3g px",
                      c->name, p->theta_deg, px);
                if (px > worst_w2c || isnan(px))
                    worst_w2c = px;
                if (p->theta_deg > max_theta)
                    max_theta = p->theta_deg;
                n_w2c++;
            }
        }
        /* the optical axis maps to the principal point (the Python model returns NaN there) */
        {
            irhs_real xyz[3] = {0, 0, 2}, uv[2];
            r = irhs_world2cam(&m, xyz, uv);
            CHECK(r == IRHS_OK && fabs((double)uv[0] - dec.u0_px) < TOL_PX &&
                  fabs((double)uv[1] - dec.v0_px) < TOL_PX, "%s: optical axis -> (u0, v0)", c->name);
        }
    }
    printf("golden (%s build): %d cases, %ld cam2world, %ld world2cam (theta up to %.1f deg), "
           "%ld no-image, %ld refused blocks\n", BUILD, nc, n_c2w, n_w2c, max_theta, n_nan, n_bad);
    printf("golden (%s build): max |error| cam2world %.3g px, world2cam %.3g px (tolerance %g px); "
           "C round trip %.3g px\n", BUILD, worst_c2w, worst_w2c, TOL_PX, worst_rt);
    CHECK(max_theta >= 95.0, "vectors reach 95 deg (%.2f)", max_theta);
    return test_summary("test_golden_" BUILD);
}
