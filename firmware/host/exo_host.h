/*
 * exo_host.h - host-only access to the firmware core, for the emulated device.
 *
 * The emulated Arduino Due (src/exo_hw_bridge, exo_hw_bridge.firmware_core) runs this
 * core, built from the same sources as the Cortex-M3 library, as a shared library it calls
 * through ctypes. These functions add what a caller without the C headers needs: the size
 * of exo_core_t, an initialisation from plain integers, a snapshot of the core's public
 * state as named integers, and the header's constants by name. Not built for the board.
 */
#ifndef EXO_HOST_H
#define EXO_HOST_H

#include <stddef.h>
#include <stdint.h>

#include "exo_core.h"

#ifdef __cplusplus
extern "C" {
#endif

/* sizeof(exo_core_t), bytes: the caller allocates the core. */
size_t exo_host_core_size(void);

/* exo_core_init with the parameters as integers (exo_params_t's fields, in its order). */
void exo_host_core_init(exo_core_t *c, uint32_t watchdog_timeout_ms, const int32_t torque_limit[EXO_NUM_JOINTS],
                        uint32_t glove_min_switch_ms, uint32_t state_decimation, uint32_t glove_off_on_estop,
                        uint32_t build_id, uint32_t control_period_us, uint32_t now_us);

/* The public state: exo_host_state_count() named integers, written to out in the order of
 * exo_host_state_name(0 .. count - 1). */
size_t exo_host_state_count(void);
const char *exo_host_state_name(size_t i);
void exo_host_state(const exo_core_t *c, int64_t *out);

/* A constant of exo_core.h / exo_protocol.h by its name without the EXO_ prefix (e.g.
 * "HW_OVERRUN"); *found is 0 for an unknown name (the value is then 0). */
int64_t exo_host_constant(const char *name, int *found);

#ifdef __cplusplus
}
#endif
#endif /* EXO_HOST_H */
