/* A/B parameter store on flash (PROTOCOL.md section 2). */
#include "irhs_fw.h"
#include "internal.h"
#include "le.h"

#include <string.h>

static const uint8_t SLOT_MAGIC[4] = {'S', 'L', 'T', '1'};
#define COMMIT_MARK 0x1C0FFEE1u

static uint32_t slot_addr(const irhs_ctx_t *ctx, int i) { return (uint32_t)i * ctx->cfg.sector_size; }

/* Read and check one slot into ctx->rec. Returns its state; *blk gets the decoded block if valid. */
static uint8_t scan_slot(irhs_ctx_t *ctx, int i, irhs_block_t *blk, uint32_t *seq, uint16_t *len)
{
    uint8_t *rec = ctx->rec;
    uint32_t addr = slot_addr(ctx, i), l, k;
    int erased = 1;
    *seq = 0;
    *len = 0;
    if (ctx->ops.flash_read(ctx->ops.flash_ctx, addr, rec, IRHS_SLOT_HDR_LEN) != 0)
        return IRHS_SLOT_INVALID;
    for (k = 0; k < IRHS_SLOT_HDR_LEN; k++)
        if (rec[k] != 0xFFu)
            erased = 0;
    if (erased)
        return IRHS_SLOT_ERASED;
    l = get_u16(rec + 8);
    if (memcmp(rec, SLOT_MAGIC, 4) != 0 || l < IRHS_BLOCK_MIN || l > IRHS_BLOCK_MAX ||
        get_u16(rec + 10) != 0 || get_u32(rec + 4) == 0)
        return IRHS_SLOT_INVALID;
    if (ctx->ops.flash_read(ctx->ops.flash_ctx, addr + IRHS_SLOT_HDR_LEN, rec + IRHS_SLOT_HDR_LEN,
                            l + 8u) != 0)
        return IRHS_SLOT_INVALID;
    if (get_u32(rec + IRHS_SLOT_HDR_LEN + l) != irhs_crc32(0, rec, IRHS_SLOT_HDR_LEN + l) ||
        get_u32(rec + IRHS_SLOT_HDR_LEN + l + 4u) != COMMIT_MARK)
        return IRHS_SLOT_INVALID;
    if (irhs_block_validate(rec + IRHS_SLOT_HDR_LEN, l, ctx->cfg.serial, ctx->cfg.width_px,
                            ctx->cfg.height_px, blk) != IRHS_R_OK)
        return IRHS_SLOT_INVALID;
    *seq = get_u32(rec + 4);
    *len = (uint16_t)l;
    return IRHS_SLOT_VALID;
}

void irhs_store_scan(irhs_ctx_t *ctx)
{
    int i, best = -1;
    uint16_t len[2];
    irhs_block_t blk;
    for (i = 0; i < 2; i++) {
        ctx->slot[i].state = scan_slot(ctx, i, &blk, &ctx->slot[i].seq, &len[i]);
        if (ctx->slot[i].state == IRHS_SLOT_VALID &&
            (best < 0 || ctx->slot[i].seq > ctx->slot[best].seq))
            best = i;
    }
    ctx->active_slot = (int8_t)best;
    ctx->active_len = 0;
    if (best < 0)
        return;
    /* re-read the winner (ctx->rec holds the last slot scanned) */
    (void)scan_slot(ctx, best, &ctx->active, &ctx->slot[best].seq, &len[best]);
    memcpy(ctx->active_raw, ctx->rec + IRHS_SLOT_HDR_LEN, len[best]);
    ctx->active_len = len[best];
    if (irhs_model_init(&ctx->model, &ctx->active) != IRHS_OK) {
        ctx->active_slot = -1;
        ctx->active_len = 0;
    }
}

static int commit_body(irhs_ctx_t *ctx, int target, uint32_t seq)
{
    uint8_t *rec = ctx->rec, *back = ctx->rec2;
    uint32_t l = ctx->staged_len, addr = slot_addr(ctx, target), body = IRHS_SLOT_HDR_LEN + l + 4u;
    uint8_t mark[4];
    memcpy(rec, SLOT_MAGIC, 4);
    put_u32(rec + 4, seq);
    put_u16(rec + 8, (uint16_t)l);
    put_u16(rec + 10, 0);
    memcpy(rec + IRHS_SLOT_HDR_LEN, ctx->staged, l);
    put_u32(rec + IRHS_SLOT_HDR_LEN + l, irhs_crc32(0, rec, IRHS_SLOT_HDR_LEN + l));
    put_u32(mark, COMMIT_MARK);
    if (ctx->ops.flash_erase(ctx->ops.flash_ctx, addr) != 0)
        return IRHS_R_FLASH_ERASE;
    if (ctx->ops.flash_prog(ctx->ops.flash_ctx, addr, rec, body) != 0)
        return IRHS_R_FLASH_PROG;
    if (ctx->ops.flash_read(ctx->ops.flash_ctx, addr, back, body) != 0 || memcmp(back, rec, body) != 0)
        return IRHS_R_FLASH_VERIFY;
    if (ctx->ops.flash_sync(ctx->ops.flash_ctx) != 0)
        return IRHS_R_FLASH_SYNC;
    if (ctx->ops.flash_prog(ctx->ops.flash_ctx, addr + body, mark, 4) != 0)
        return IRHS_R_FLASH_PROG;
    if (ctx->ops.flash_read(ctx->ops.flash_ctx, addr + body, back, 4) != 0 || memcmp(back, mark, 4) != 0)
        return IRHS_R_FLASH_VERIFY;
    if (ctx->ops.flash_sync(ctx->ops.flash_ctx) != 0)
        return IRHS_R_FLASH_SYNC;
    return IRHS_R_OK;
}

int irhs_store_commit(irhs_ctx_t *ctx)
{
    int r, target;
    uint32_t seq;
    if (ctx->staged_len == 0) {
        r = IRHS_R_NO_STAGED;
    } else {
        r = irhs_block_validate(ctx->staged, ctx->staged_len, ctx->cfg.serial, ctx->cfg.width_px,
                                ctx->cfg.height_px, NULL);
    }
    if (r != IRHS_R_OK) {
        ctx->last_commit = (uint8_t)r;
        return r;
    }
    target = ctx->active_slot == 0 ? 1 : 0;
    seq = ctx->active_slot >= 0 ? ctx->slot[ctx->active_slot].seq + 1u : 1u;
    r = commit_body(ctx, target, seq);
    if (r != IRHS_R_OK) {
        /* the active slot was not touched: keep it; the target slot is now unknown */
        ctx->slot[target].state = IRHS_SLOT_INVALID;
        ctx->slot[target].seq = 0;
        ctx->last_commit = (uint8_t)r;
        return r;
    }
    irhs_store_scan(ctx);
    if (ctx->active_slot != target || ctx->slot[target].seq != seq) {
        ctx->last_commit = IRHS_R_RESCAN;
        return IRHS_R_RESCAN;
    }
    ctx->staged_len = 0;
    ctx->last_commit = IRHS_R_OK;
    if (ctx->commits < 255u)
        ctx->commits++;
    return IRHS_R_OK;
}
