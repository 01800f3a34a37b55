/* Exhaustive power-cut test of a commit (PROTOCOL.md section 2).
 *
 * For three starting states (uncalibrated; block in A; newer block in B and an older one in A), the
 * commit of a new block is interrupted at every byte operation (every byte of the erase and of each
 * program) with four damage models of the RAM flash (the cut byte partially programmed/erased, the
 * rest of the operation partial, the rest random garbage, a clean cut). After power returns the unit
 * must boot with exactly the old block or exactly the new one (uncalibrated only if it was before),
 * and a later commit must succeed. Prints the number of runs and of bad outcomes. */
#include "testutil.h"

#include <string.h>

static uint8_t image[IRHS_RAMFLASH_MAX];

/* A valid block for the golden case's serial, with u0 shifted by du (so blocks differ). */
static size_t make_block(const g_case_t *c, double du, uint8_t *out)
{
    irhs_block_t b = c->blk;
    b.u0_px += du;
    return irhs_block_encode(&b, out, IRHS_BLOCK_MAX);
}

static int commit(t_unit_t *u, const uint8_t *blk, size_t len)
{
    memcpy(u->ctx.staged, blk, len);
    u->ctx.staged_len = (uint16_t)len;
    return irhs_store_commit(&u->ctx);
}

static int active_is(const t_unit_t *u, const uint8_t *blk, size_t len)
{
    return u->ctx.active_slot >= 0 && u->ctx.active_len == len && memcmp(u->ctx.active_raw, blk, len) == 0;
}

/* The emulator itself: NOR semantics, bounds, cut behaviour. */
static void test_ramflash(void)
{
    static irhs_ramflash_t rf;
    uint8_t b[4] = {0xF0, 0x0F, 0xAA, 0x55}, r[4];
    CHECK(irhs_ramflash_init(&rf, 100) != 0 && irhs_ramflash_init(&rf, 256) == 0, "sector size range");
    CHECK(irhs_ramflash_read(&rf, 0, r, 4) == 0 && r[0] == 0xFF && r[3] == 0xFF, "starts erased");
    irhs_ramflash_prog(&rf, 10, b, 4);
    b[0] = 0x0F; b[1] = 0xF0; b[2] = 0xFF; b[3] = 0x00;
    irhs_ramflash_prog(&rf, 10, b, 4);                   /* programming only clears bits */
    irhs_ramflash_read(&rf, 10, r, 4);
    CHECK(r[0] == 0x00 && r[1] == 0x00 && r[2] == 0xAA && r[3] == 0x00, "program = AND");
    CHECK(irhs_ramflash_prog(&rf, 510, b, 4) != 0 && irhs_ramflash_read(&rf, 509, r, 4) != 0 &&
          irhs_ramflash_erase(&rf, 512) != 0, "out-of-range ops refused");
    irhs_ramflash_prog(&rf, 300, b, 4);
    irhs_ramflash_erase(&rf, 10);                        /* erases sector 0 only */
    irhs_ramflash_read(&rf, 10, r, 4);
    CHECK(r[0] == 0xFF && r[3] == 0xFF, "erase -> 0xFF");
    irhs_ramflash_read(&rf, 300, r, 4);
    CHECK(r[0] == 0x0F && r[3] == 0x00, "the other sector is untouched");
    irhs_ramflash_cut_after(&rf, 2, 3, 1);
    b[0] = b[1] = b[2] = b[3] = 0x00;
    CHECK(irhs_ramflash_prog(&rf, 20, b, 4) != 0, "cut during a program");
    CHECK(irhs_ramflash_read(&rf, 20, r, 4) != 0 && irhs_ramflash_sync(&rf) != 0, "no power: ops fail");
    irhs_ramflash_power_on(&rf);
    irhs_ramflash_read(&rf, 20, r, 4);
    CHECK(r[0] == 0x00 && r[1] == 0x00 && r[2] == 0xFF && r[3] == 0xFF, "2 bytes done, clean cut at the 3rd");
}

int main(int argc, char **argv)
{
    g_case_t *cases;
    static t_unit_t u;
    uint8_t b_old1[IRHS_BLOCK_MAX], b_old2[IRHS_BLOCK_MAX], b_new[IRHS_BLOCK_MAX], b_next[IRHS_BLOCK_MAX];
    size_t l_old1, l_old2, l_new, l_next;
    long runs = 0, bad = 0, got_old = 0, got_new = 0, cut_points = 0;
    int scen;
    uint32_t sector = 4096;
    if (argc < 2) {
        fprintf(stderr, "usage: %s vectors_v1.txt\n", argv[0]);
        return 2;
    }
    golden_load(argv[1], &cases);
    test_ramflash();
    l_old1 = make_block(&cases[0], 0.0, b_old1);
    l_old2 = make_block(&cases[0], 0.25, b_old2);
    l_new = make_block(&cases[0], 0.5, b_new);
    l_next = make_block(&cases[0], 0.75, b_next);

    for (scen = 0; scen < 3; scen++) {
        const uint8_t *old = scen == 0 ? NULL : scen == 1 ? b_old1 : b_old2;
        size_t l_old = scen == 0 ? 0 : scen == 1 ? l_old1 : l_old2;
        uint64_t ops0, k_ops, cut;
        uint32_t img_len;
        int mode;
        /* the starting flash image */
        t_unit_init(&u, cases[0].serial, sector);
        if (scen >= 1)
            CHECK(commit(&u, b_old1, l_old1) == IRHS_R_OK, "setup commit 1");
        if (scen == 2)
            CHECK(commit(&u, b_old2, l_old2) == IRHS_R_OK && u.ctx.active_slot == 1, "setup commit 2");
        img_len = irhs_ramflash_save(&u.flash, image, sizeof image);
        /* the byte operations of one uninterrupted commit */
        ops0 = u.flash.byte_ops;
        CHECK(commit(&u, b_new, l_new) == IRHS_R_OK, "uninterrupted commit");
        k_ops = u.flash.byte_ops - ops0;
        cut_points += (long)k_ops;
        for (mode = 0; mode < 4; mode++) {
            for (cut = 0; cut < k_ops; cut++) {
                int r, outcome_ok;
                irhs_ramflash_load(&u.flash, image, img_len);
                irhs_ramflash_power_on(&u.flash);
                irhs_boot(&u.ctx);
                irhs_ramflash_cut_after(&u.flash, cut, (uint8_t)mode, (uint32_t)(cut * 2654435761u + 1u));
                r = commit(&u, b_new, l_new);
                CHECK(r != IRHS_R_OK, "scenario %d mode %d cut %lu: commit reported success", scen, mode,
                      (unsigned long)cut);
                /* power returns */
                irhs_ramflash_power_on(&u.flash);
                irhs_boot(&u.ctx);
                runs++;
                if (active_is(&u, b_new, l_new)) {
                    got_new++;
                    outcome_ok = 1;
                } else if (old != NULL) {
                    outcome_ok = active_is(&u, old, l_old);
                    got_old += outcome_ok;
                } else {
                    outcome_ok = u.ctx.active_slot < 0;
                    got_old += outcome_ok;
                }
                /* and the unit still takes a commit */
                if (outcome_ok) {
                    outcome_ok = commit(&u, b_next, l_next) == IRHS_R_OK;
                    irhs_boot(&u.ctx);
                    outcome_ok = outcome_ok && active_is(&u, b_next, l_next);
                }
                if (!outcome_ok) {
                    bad++;
                    CHECK(0, "scenario %d mode %d cut %lu: bad outcome (active slot %d)", scen, mode,
                          (unsigned long)cut, u.ctx.active_slot);
                }
            }
        }
    }
    printf("power-cut: %ld cut points (every byte op of 3 commits) x 4 damage models = %ld runs: "
           "old block %ld, new block %ld, bad outcomes %ld\n", cut_points, runs, got_old, got_new, bad);
    CHECK(runs > 3 * 4 * 4096, "every erase byte was a cut point (%ld runs)", runs);
    return test_summary("test_powercut");
}
