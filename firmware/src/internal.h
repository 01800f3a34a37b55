/* Private declarations shared by the firmware sources. */
#ifndef IRHS_INTERNAL_H
#define IRHS_INTERNAL_H
#include "irhs_fw.h"

#define IRHS_SLOT_ERASED 0u
#define IRHS_SLOT_VALID 1u
#define IRHS_SLOT_INVALID 2u

void irhs_store_scan(irhs_ctx_t *ctx);

#endif
