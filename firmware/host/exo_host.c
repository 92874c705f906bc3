/* exo_host.c - host-only access to the firmware core (see exo_host.h). */
#include "exo_host.h"

#include <string.h>

size_t exo_host_core_size(void)
{
    return sizeof(exo_core_t);
}

void exo_host_core_init(exo_core_t *c, uint32_t watchdog_timeout_ms, const int32_t torque_limit[EXO_NUM_JOINTS],
                        uint32_t glove_min_switch_ms, uint32_t state_decimation, uint32_t glove_off_on_estop,
                        uint32_t build_id, uint32_t control_period_us, uint32_t now_us)
{
    exo_params_t p;
    unsigned j;
    p.watchdog_timeout_ms = watchdog_timeout_ms;
    for (j = 0; j < EXO_NUM_JOINTS; j++) {
        p.torque_limit[j] = torque_limit[j];
    }
    p.glove_min_switch_ms = glove_min_switch_ms;
    p.state_decimation = state_decimation;
    p.glove_off_on_estop = glove_off_on_estop;
    exo_core_init(c, &p, build_id, control_period_us, now_us);
}

static const char *const state_names[] = {
    "applied_0",           "applied_1",          "applied_2",        "motors_enabled",
    "glove_on",            "glove_requested",    "mode",             "faults",
    "last_cmd_seq",        "tick_count",         "tx_len",           "tx_dropped",
    "watchdog_timeout_ms", "torque_limit_0",     "torque_limit_1",   "torque_limit_2",
    "glove_min_switch_ms", "state_decimation",   "glove_off_on_estop", "rx_frames_ok",
    "rx_err_crc",          "rx_err_framing",     "rx_err_length",    "rx_err_version",
    "rx_err_unknown_type",
};
#define N_STATE (sizeof(state_names) / sizeof(state_names[0]))

size_t exo_host_state_count(void)
{
    return N_STATE;
}

const char *exo_host_state_name(size_t i)
{
    return i < N_STATE ? state_names[i] : NULL;
}

void exo_host_state(const exo_core_t *c, int64_t *out)
{
    const exo_rx_stats_t *s = &c->dec.stats;
    const int64_t values[N_STATE] = {
        c->applied[0],
        c->applied[1],
        c->applied[2],
        c->motors_enabled,
        c->glove_on,
        c->glove_requested,
        c->mode,
        c->faults,
        c->last_cmd_seq,
        c->tick_count,
        c->tx_len,
        c->tx_dropped,
        c->params.watchdog_timeout_ms,
        c->params.torque_limit[0],
        c->params.torque_limit[1],
        c->params.torque_limit[2],
        c->params.glove_min_switch_ms,
        c->params.state_decimation,
        c->params.glove_off_on_estop,
        s->frames_ok,
        s->err_crc,
        s->err_framing,
        s->err_length,
        s->err_version,
        s->err_unknown_type,
    };
    memcpy(out, values, sizeof(values));
}

static const struct {
    const char *name;
    int64_t value;
} constants[] = {
    {"NUM_JOINTS", EXO_NUM_JOINTS},
    {"FW_MAJOR", EXO_FW_MAJOR},
    {"FW_MINOR", EXO_FW_MINOR},
    {"FW_PATCH", EXO_FW_PATCH},
    {"HW_DRIVER_FAULT", EXO_HW_DRIVER_FAULT},
    {"HW_ENCODER_FAULT", EXO_HW_ENCODER_FAULT},
    {"HW_OVERRUN", EXO_HW_OVERRUN},
    {"GLOVE_STATE_EVERY_TICKS", EXO_GLOVE_STATE_EVERY_TICKS},
    {"LINK_STATS_EVERY_TICKS", EXO_LINK_STATS_EVERY_TICKS},
    {"TX_CAPACITY", EXO_TX_CAPACITY},
    {"MODE_DISABLED", EXO_MODE_DISABLED},
    {"MODE_ENABLED", EXO_MODE_ENABLED},
    {"MODE_ESTOP", EXO_MODE_ESTOP},
    {"FAULT_ESTOP", EXO_FAULT_ESTOP},
    {"FAULT_WATCHDOG", EXO_FAULT_WATCHDOG},
    {"FAULT_LIMIT", EXO_FAULT_LIMIT},
    {"FAULT_HW", EXO_FAULT_HW},
    {"FAULT_OVERRUN", EXO_FAULT_OVERRUN},
};

int64_t exo_host_constant(const char *name, int *found)
{
    size_t i;
    for (i = 0; i < sizeof(constants) / sizeof(constants[0]); i++) {
        if (strcmp(constants[i].name, name) == 0) {
            *found = 1;
            return constants[i].value;
        }
    }
    *found = 0;
    return 0;
}
