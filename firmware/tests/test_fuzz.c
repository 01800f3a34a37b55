/* Fuzz test of the UDS service: mutated and random request PDUs.
 *
 *   test_fuzz VECTORS [N_PDUS] [SEED]
 *
 * Each request and response buffer is heap-allocated at its exact size, so AddressSanitizer catches
 * any read or write outside them. Invariants checked after every PDU:
 *   - the response is empty, a 3-byte negative response to this SID, or a positive response (SID+0x40);
 *   - the active block changes only through a positive response to "31 01 02 01" sent in the
 *     programming session while unlocked, and then equals the staged block, which was valid for
 *     this unit's serial;
 *   - after a power cut during a commit the unit boots with the old block or that valid staged one;
 *   - a reboot from flash gives back the same active block (checked every 2000 PDUs).
 * Prints the counts (PDUs, positive/negative responses, successful commits, power cuts). */
#include "testutil.h"

#include <stdlib.h>
#include <string.h>

static uint64_t rs = 88172645463325252ULL;
static uint32_t rnd(void)
{
    rs ^= rs << 13;
    rs ^= rs >> 7;
    rs ^= rs << 17;
    return (uint32_t)(rs >> 11);
}
static uint32_t below(uint32_t n) { return n ? rnd() % n : 0; }

/* frame provider: bytes are a function of the offset; reads outside the image are violations */
static uint32_t fr_total, fr_id;
static long violations;
static int fz_capture(void *user, uint32_t id, const irhs_window_t *w, uint32_t n, uint32_t *ts)
{
    uint32_t i;
    (void)user;
    fr_total = 0;
    for (i = 0; i < n; i++)
        fr_total += 2u * w[i].width * w[i].height;
    fr_id = id;
    *ts = id * 10u;
    return below(50) == 0 ? -1 : 0;
}
static int fz_read(void *user, uint32_t off, uint8_t *buf, uint32_t len)
{
    uint32_t i;
    (void)user;
    if (off > fr_total || len > fr_total - off) {
        violations++;
        fprintf(stderr, "frame_read outside the image: off %u len %u total %u\n", off, len, fr_total);
        return -1;
    }
    for (i = 0; i < len; i++)
        buf[i] = (uint8_t)((off + i) * 31u + fr_id);
    return 0;
}

typedef struct { uint8_t b[600]; size_t n; } tmpl_t;
static tmpl_t T[64];
static int nt;

static void add_hex(const char *hex) { T[nt].n = hex2bin(hex, T[nt].b, sizeof T[nt].b); nt++; }
static void add_wdbi(const uint8_t *blk, size_t len)
{
    T[nt].b[0] = 0x2E; T[nt].b[1] = 0xFD; T[nt].b[2] = 0x01;
    memcpy(T[nt].b + 3, blk, len);
    T[nt].n = 3 + len;
    nt++;
}

/* An invariant: counted as a check, a violation is counted and printed. */
#define INV(cond, ...)                                                                            \
    do {                                                                                          \
        CHECK(cond, __VA_ARGS__);                                                                 \
        if (!(cond))                                                                              \
            bad++;                                                                                \
    } while (0)

static void random_points(uint8_t *b, size_t *n, size_t per)
{
    size_t k = 1 + below(6), i;
    b[4] = (uint8_t)k;
    for (i = 0; i < k * per; i++)
        b[5 + i] = (uint8_t)rnd();
    if (below(2)) { /* plausible doubles instead of random bit patterns */
        for (i = 0; i < k * per / 8; i++) {
            double d = (double)below(400) - 8.0 + (double)below(1000) / 1000.0;
            uint64_t v;
            int j;
            memcpy(&v, &d, 8);
            for (j = 0; j < 8; j++)
                b[5 + 8 * i + j] = (uint8_t)(v >> (8 * j));
        }
    }
    *n = 5 + k * per;
}

int main(int argc, char **argv)
{
    g_case_t *cases;
    static t_unit_t u;
    static uint8_t alt[IRHS_BLOCK_MAX], pre_staged[IRHS_BLOCK_MAX], shadow[IRHS_BLOCK_MAX];
    static uint8_t last_seed[IRHS_SEED_LEN];
    long n_pdus = 100000, i, pos = 0, neg = 0, none = 0, commits = 0, cuts = 0, bad = 0;
    size_t l_alt, k, shadow_len = 0;
    int have_seed = 0, nc, idx_commit = 0, script[8], ns = 0, sp = 0;
    irhs_block_t b;
    if (argc < 2) {
        fprintf(stderr, "usage: %s VECTORS [N_PDUS] [SEED]\n", argv[0]);
        return 2;
    }
    nc = golden_load(argv[1], &cases);
    if (argc > 2)
        n_pdus = atol(argv[2]);
    if (argc > 3)
        rs ^= (uint64_t)atoll(argv[3]) * 0x9E3779B97F4A7C15ULL;
    t_unit_init(&u, cases[0].serial, 4096);
    u.ctx.ops.frame_capture = fz_capture;
    u.ctx.ops.frame_read = fz_read;
    b = cases[0].blk;
    b.u0_px += 2.0;
    l_alt = irhs_block_encode(&b, alt, sizeof alt);

    add_hex("10 01"); add_hex("10 02"); add_hex("10 03"); add_hex("10 82"); add_hex("11 01");
    add_hex("11 03"); add_hex("3E 00"); add_hex("3E 80"); add_hex("27 01"); add_hex("27 01");
    add_hex("27 02"); /* index 10: the key, rebuilt from the last seed */
    add_hex("22 F1 8C"); add_hex("22 F1 95 FD 00"); add_hex("22 FD 01 FD 02 FD 03 FD 04");
    add_wdbi(cases[0].block, cases[0].block_len); add_wdbi(alt, l_alt);
    if (nc > 1)
        add_wdbi(cases[1].block, cases[1].block_len);
    for (k = 0; k < cases[0].n_bad && nt < 48; k++)
        add_wdbi(cases[0].bad[k].data, cases[0].bad[k].len);
    idx_commit = nt;
    add_hex("31 01 02 01"); add_hex("31 01 02 01"); add_hex("31 01 02 01");
    add_hex("31 01 02 02"); add_hex("31 01 02 03");   /* points filled at random */
    add_hex("31 01 02 04 00"); add_hex("31 01 02 04 02 00 00 00 00 10 00 10 00 70 01 10 01 10 00 10 00");
    add_hex("35 00 44 F0 00 00 00 00 00 10 00"); add_hex("35 00 44 F0 00 00 00 00 03 60 00");
    add_hex("36 01"); add_hex("36 02"); add_hex("36 03"); add_hex("37");

    for (i = 0; i < n_pdus; i++) {
        uint8_t *req, *resp;
        size_t len, cap, n;
        uint32_t choice = below(100);
        int t = (int)below((uint32_t)nt), was_prog_unlocked, staged_ok, cut_armed = 0, scripted = 0;
        static uint8_t buf[IRHS_MAX_PDU + 64];
        /* now and then a whole programming sequence: session, seed, key, staged block, commit */
        if (sp >= ns && below(40) == 0) {
            ns = 0;
            sp = 0;
            script[ns++] = 1;
            script[ns++] = 8;
            script[ns++] = 10;
            script[ns++] = 14 + (int)below(3);
            script[ns++] = idx_commit;
        }
        if (sp < ns) {
            t = script[sp++];
            scripted = 1;
            choice = below(10) == 0 ? 60 : 0;   /* mostly unmutated */
        }
        /* build the request */
        if (choice < 85) {
            memcpy(buf, T[t].b, T[t].n);
            len = T[t].n;
            if (t == 10) { /* sendKey: right key most of the time */
                buf[0] = 0x27; buf[1] = 0x02;
                if (have_seed && (scripted || below(10) < 7))
                    irhs_hmac_sha256((const uint8_t *)IRHS_DEMO_KEY, 32, last_seed, IRHS_SEED_LEN, buf + 2);
                else
                    for (k = 0; k < IRHS_KEY_LEN; k++)
                        buf[2 + k] = (uint8_t)rnd();
                len = 2 + IRHS_KEY_LEN;
            }
            if (len == 4 && buf[0] == 0x31 && (buf[3] == 0x02 || buf[3] == 0x03))
                random_points(buf, &len, buf[3] == 0x02 ? 16 : 24);
            if (buf[0] == 0x36 && below(2))
                buf[1] = (uint8_t)rnd();
            if (choice >= 50) { /* mutate */
                int m, nm = 1 + (int)below(4);
                for (m = 0; m < nm; m++) {
                    uint32_t op = below(6), at = len ? below((uint32_t)len) : 0;
                    if (op == 0 && len) buf[at] ^= (uint8_t)(1u << below(8));
                    else if (op == 1 && len) buf[at] = (uint8_t)rnd();
                    else if (op == 2 && len < 700) { memmove(buf + at + 1, buf + at, len - at); buf[at] = (uint8_t)rnd(); len++; }
                    else if (op == 3 && len > 1) { memmove(buf + at, buf + at + 1, len - at - 1); len--; }
                    else if (op == 4) len = below((uint32_t)len + 1);
                    else { size_t e = below(40); while (e-- && len < 700) buf[len++] = (uint8_t)rnd(); }
                }
            }
        } else {
            static const uint8_t sids[] = {0x10, 0x11, 0x22, 0x27, 0x2E, 0x31, 0x34, 0x35, 0x36, 0x37, 0x3E};
            len = below(10) == 0 ? below(IRHS_MAX_PDU + 40) : below(64);
            for (k = 0; k < len; k++)
                buf[k] = (uint8_t)rnd();
            if (len && below(4))
                buf[0] = sids[below(sizeof sids)];
        }
        req = (uint8_t *)malloc(len ? len : 1);
        memcpy(req, buf, len);
        cap = below(8) == 0 ? 1 + below(80) : IRHS_MAX_PDU + below(9);
        resp = (uint8_t *)malloc(cap);
        /* time passes: mostly short gaps, sometimes long ones (S3 timeout, lockout expiry) */
        u.now_ms += below(20) == 0 ? 4000 + below(8000) : below(300);
        /* state before */
        was_prog_unlocked = u.ctx.session == 2 && u.ctx.unlocked;
        staged_ok = u.ctx.staged_len > 0 &&
                    irhs_block_validate(u.ctx.staged, u.ctx.staged_len, u.cfg.serial, 384, 288, NULL) == 0;
        memcpy(pre_staged, u.ctx.staged, u.ctx.staged_len);
        shadow_len = u.ctx.active_len;
        memcpy(shadow, u.ctx.active_raw, shadow_len);
        if (len == 4 && req[0] == 0x31 && req[1] == 0x01 && req[2] == 0x02 && req[3] == 0x01 && below(20) == 0) {
            irhs_ramflash_cut_after(&u.flash, below(4400), (uint8_t)below(4), rnd());
            cut_armed = 1;
        }

        n = irhs_uds_handle(&u.ctx, req, len, resp, cap);

        INV(n <= cap, "pdu %ld: response %zu > cap %zu", i, n, cap);
        if (n == 0) {
            none++;
        } else if (resp[0] == 0x7F) {
            neg++;
            INV(n == 3 && resp[1] == req[0], "pdu %ld: malformed negative response", i);
        } else {
            pos++;
            INV(resp[0] == (uint8_t)(req[0] + 0x40), "pdu %ld: response SID %02x to %02x", i, resp[0], req[0]);
            if (req[0] == 0x27 && req[1] == 0x01 && n == 2 + IRHS_SEED_LEN) {
                memcpy(last_seed, resp + 2, IRHS_SEED_LEN);
                have_seed = 1;
            }
        }
        if (cut_armed) {
            int is_old, is_new;
            cuts++;
            irhs_ramflash_power_on(&u.flash);
            irhs_boot(&u.ctx);
            is_old = u.ctx.active_len == shadow_len && memcmp(u.ctx.active_raw, shadow, shadow_len) == 0;
            is_new = was_prog_unlocked && staged_ok && u.ctx.active_len > 0 &&
                     memcmp(u.ctx.active_raw, pre_staged, u.ctx.active_len) == 0;
            INV(is_old || is_new, "pdu %ld: after a power cut neither the old nor the staged block", i);
            if (is_new && !is_old)
                commits++;
        } else if (u.ctx.active_len != shadow_len || memcmp(u.ctx.active_raw, shadow, shadow_len) != 0) {
            int legit = len == 4 && req[0] == 0x31 && req[1] == 0x01 && req[2] == 0x02 && req[3] == 0x01 &&
                        n == 14 && resp[0] == 0x71 && resp[4] == 0 && was_prog_unlocked && staged_ok &&
                        memcmp(u.ctx.active_raw, pre_staged, u.ctx.active_len) == 0;
            INV(legit, "pdu %ld: active block changed without a valid unlocked commit (req %02x len %zu,"
                " resp %02x %02x %02x len %zu cap %zu)", i, len ? req[0] : 0, len, n ? resp[0] : 0,
                n > 1 ? resp[1] : 0, n > 2 ? resp[2] : 0, n, cap);
            commits++;
        }
        if (i % 2000 == 1999) {
            shadow_len = u.ctx.active_len;
            memcpy(shadow, u.ctx.active_raw, shadow_len);
            irhs_boot(&u.ctx);
            INV(u.ctx.active_len == shadow_len && memcmp(u.ctx.active_raw, shadow, shadow_len) == 0,
                "pdu %ld: reboot from flash changed the active block", i);
        }
        free(req);
        free(resp);
    }
    CHECK(violations == 0, "frame reads outside the image: %ld", violations);
    CHECK(commits > 0 && pos > n_pdus / 20, "the fuzzer reached the commit path (%ld) and positive responses", commits);
    printf("fuzz: %ld PDUs: %ld positive, %ld negative, %ld no response; %ld block changes by commit, "
           "%ld power cuts during commits; %ld invariant violations\n", n_pdus, pos, neg, none, commits, cuts, bad);
    return test_summary("test_fuzz");
}
