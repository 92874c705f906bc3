/* link_check.c - Cortex-M3 link check of the core (make cross): every core entry point is
 * referenced, so the link fails if the core needs anything newlib-nano does not provide. */
#include "exo_core.h"

static exo_core_t core;

int main(void)
{
    static const uint8_t heartbeat[] = {0x00, 0x03, 0x01, 0x01, 0x01, 0x01, 0x05, 0xc8, 0xb9, 0xfe, 0x43, 0x00};
    int32_t counts[EXO_NUM_JOINTS] = {0, 0, 0};
    uint8_t out[64];
    exo_core_init(&core, NULL, 0u, 2000u, 0u);
    exo_core_rx(&core, heartbeat, sizeof(heartbeat), 100u);
    exo_core_tick(&core, 2000u, counts, 0u);
    return (int)exo_core_tx_read(&core, out, sizeof(out));
}
