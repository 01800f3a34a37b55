#include "testutil.h"

#include <stdlib.h>
#include <string.h>

long g_checks, g_fails;

int test_summary(const char *name)
{
    printf("%s: %ld checks, %ld failed\n", name, g_checks, g_fails);
    return g_fails == 0 ? 0 : 1;
}

size_t hex2bin(const char *hex, uint8_t *out, size_t cap)
{
    size_t n = 0;
    int hi = -1;
    for (; *hex; hex++) {
        int v;
        char c = *hex;
        if (c >= '0' && c <= '9')
            v = c - '0';
        else if (c >= 'a' && c <= 'f')
            v = c - 'a' + 10;
        else if (c >= 'A' && c <= 'F')
            v = c - 'A' + 10;
        else
            continue;
        if (hi < 0) {
            hi = v;
        } else {
            if (n >= cap) {
                fprintf(stderr, "hex2bin: output too small\n");
                exit(2);
            }
            out[n++] = (uint8_t)(hi * 16 + v);
            hi = -1;
        }
    }
    return n;
}

static g_case_t g_cases[G_MAX_CASES];

static void copy_field(char *dst, size_t n, const char *src)
{
    size_t l = strlen(src);
    memset(dst, 0, n);
    memcpy(dst, src, l < n ? l : n);
}

/* Next space-separated token of *p (C99 has no strtok_r). */
static char *tok(char **p)
{
    char *s = *p, *t;
    while (*s == ' ' || *s == '\n' || *s == '\r')
        s++;
    if (*s == '\0')
        return NULL;
    t = s;
    while (*s != '\0' && *s != ' ' && *s != '\n' && *s != '\r')
        s++;
    if (*s != '\0')
        *s++ = '\0';
    *p = s;
    return t;
}

static double num(char **save)
{
    char *t = tok(save);
    if (t == NULL) {
        fprintf(stderr, "golden: missing number\n");
        exit(2);
    }
    return strtod(t, NULL);
}

static char *word(char **save)
{
    char *t = tok(save);
    if (t == NULL) {
        fprintf(stderr, "golden: missing field\n");
        exit(2);
    }
    return t;
}

int golden_load(const char *path, g_case_t **cases)
{
    static char line[8192];
    FILE *f = fopen(path, "r");
    int n = 0;
    g_case_t *c = NULL;
    if (f == NULL) {
        fprintf(stderr, "golden: cannot open %s\n", path);
        exit(2);
    }
    while (fgets(line, sizeof line, f) != NULL) {
        char *save = line;
        char *tag = tok(&save);
        if (tag == NULL || tag[0] == '#')
            continue;
        if (strcmp(tag, "case") == 0) {
            unsigned i;
            if (n >= G_MAX_CASES) {
                fprintf(stderr, "golden: too many cases\n");
                exit(2);
            }
            c = &g_cases[n++];
            memset(c, 0, sizeof *c);
            copy_field(c->name, sizeof c->name - 1, word(&save));
            copy_field(c->serial, IRHS_SERIAL_LEN, word(&save));
            memcpy(c->blk.serial, c->serial, IRHS_SERIAL_LEN);
            c->blk.model_type = IRHS_MODEL_SCARAMUZZA;
            c->blk.u0_px = num(&save);
            c->blk.v0_px = num(&save);
            c->blk.k = num(&save);
            c->blk.s = num(&save);
            c->blk.width_px = (uint16_t)num(&save);
            c->blk.height_px = (uint16_t)num(&save);
            c->blk.order = (uint8_t)num(&save);
            for (i = 0; i < c->blk.order; i++)
                c->blk.a[i] = num(&save);
        } else if (c == NULL) {
            fprintf(stderr, "golden: %s before case\n", tag);
            exit(2);
        } else if (strcmp(tag, "meta") == 0) {
            c->blk.calib_time_unix_s = (int64_t)strtoll(word(&save), NULL, 10);
            copy_field(c->blk.station_id, 16, word(&save));
            copy_field(c->blk.run_id, 32, word(&save));
            c->blk.mre_px = num(&save);
            copy_field(c->blk.station_sw_version, 16, word(&save));
        } else if (strcmp(tag, "block") == 0) {
            c->block_len = hex2bin(word(&save), c->block, sizeof c->block);
        } else if (strcmp(tag, "c2w") == 0 && c->n_c2w < G_MAX_PTS) {
            g_c2w_t *p = &c->c2w[c->n_c2w++];
            p->u = num(&save); p->v = num(&save);
            p->x = num(&save); p->y = num(&save); p->z = num(&save);
            p->scale = num(&save);
        } else if (strcmp(tag, "w2c") == 0 && c->n_w2c < G_MAX_PTS) {
            g_w2c_t *p = &c->w2c[c->n_w2c++];
            p->x = num(&save); p->y = num(&save); p->z = num(&save);
            p->u = num(&save); p->v = num(&save);
            p->theta_deg = num(&save);
        } else if (strcmp(tag, "bad") == 0 && c->n_bad < G_MAX_BAD) {
            g_bad_t *b = &c->bad[c->n_bad++];
            b->code = (int)num(&save);
            copy_field(b->what, sizeof b->what - 1, word(&save));
            b->len = hex2bin(word(&save), b->data, sizeof b->data);
        }
    }
    fclose(f);
    *cases = g_cases;
    return n;
}

static uint32_t t_clock(void *user) { return ((t_unit_t *)user)->now_ms; }

void t_unit_init(t_unit_t *u, const char *serial, uint32_t sector_size)
{
    memset(u, 0, sizeof *u);
    copy_field(u->cfg.serial, IRHS_SERIAL_LEN, serial);
    memcpy(u->cfg.secret, IRHS_DEMO_KEY, IRHS_SECRET_LEN);
    u->cfg.width_px = 384;
    u->cfg.height_px = 288;
    u->cfg.sector_size = sector_size;
    u->cfg.rng_seed = 1234;
    irhs_ramflash_init(&u->flash, sector_size);
    irhs_ops_use_ramflash(&u->ops, &u->flash);
    u->ops.user = u;
    u->ops.clock_ms = t_clock;
    u->now_ms = 1000;
    if (irhs_init(&u->ctx, &u->cfg, &u->ops) != IRHS_OK) {
        fprintf(stderr, "t_unit_init: irhs_init failed\n");
        exit(2);
    }
}

size_t t_req_bin(t_unit_t *u, const uint8_t *req, size_t len, uint8_t *resp, size_t cap)
{
    return irhs_uds_handle(&u->ctx, req, len, resp, cap);
}

size_t t_req(t_unit_t *u, const char *hex, uint8_t *resp, size_t cap)
{
    static uint8_t req[IRHS_MAX_PDU + 16];
    size_t n = hex2bin(hex, req, sizeof req);
    return t_req_bin(u, req, n, resp, cap);
}

int t_unlock(t_unit_t *u, uint8_t session)
{
    uint8_t req[2 + IRHS_KEY_LEN], resp[64];
    size_t n;
    req[0] = 0x10;
    req[1] = session;
    if (t_req_bin(u, req, 2, resp, sizeof resp) != 6 || resp[0] != 0x50)
        return 0;
    req[0] = 0x27;
    req[1] = 0x01;
    n = t_req_bin(u, req, 2, resp, sizeof resp);
    if (n != 2 + IRHS_SEED_LEN || resp[0] != 0x67)
        return 0;
    req[1] = 0x02;
    irhs_hmac_sha256((const uint8_t *)IRHS_DEMO_KEY, IRHS_SECRET_LEN, resp + 2, IRHS_SEED_LEN, req + 2);
    n = t_req_bin(u, req, sizeof req, resp, sizeof resp);
    return n == 2 && resp[0] == 0x67 && resp[1] == 0x02;
}
