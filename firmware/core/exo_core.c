/* exo_core.c - device logic: commands, limits, watchdog, e-stop latch, glove, faults.
 * See exo_core.h and src/exo_hw_bridge/doc/protocol.md section 7 ("Device behaviour"). */
#include "exo_core.h"

#include <string.h>

void exo_params_default(exo_params_t *p)
{
    p->watchdog_timeout_ms = 50u;
    p->torque_limit[0] = 4000;
    p->torque_limit[1] = 4000;
    p->torque_limit[2] = 2000;
    p->glove_min_switch_ms = 500u;
    p->state_decimation = 1u;
    p->glove_off_on_estop = 1u;
}

static void queue_fields(exo_core_t *c, uint8_t type, const int64_t *fields, unsigned n)
{
    uint8_t wire[EXO_MAX_WIRE];
    size_t len = exo_encode_fields(type, c->tx_seq, fields, n, wire);
    c->tx_seq = (uint16_t)(c->tx_seq + 1u); /* a dropped frame still uses its number: the host sees the gap */
    if (len == 0u || (size_t)c->tx_len + len > sizeof(c->tx)) {
        c->tx_dropped++;
        return;
    }
    memcpy(&c->tx[c->tx_len], wire, len);
    c->tx_len = (uint16_t)(c->tx_len + len);
}

static void send_version(exo_core_t *c)
{
    int64_t f[6];
    f[0] = EXO_PROTOCOL_VERSION;
    f[1] = EXO_FW_MAJOR;
    f[2] = EXO_FW_MINOR;
    f[3] = EXO_FW_PATCH;
    f[4] = c->build_id;
    f[5] = c->control_period_us;
    queue_fields(c, EXO_MSG_FIRMWARE_VERSION, f, 6u);
}

static void send_ack(exo_core_t *c, const exo_frame_t *fr, uint8_t result, int32_t detail)
{
    int64_t f[4];
    f[0] = fr->seq;
    f[1] = fr->type;
    f[2] = result;
    f[3] = detail;
    queue_fields(c, EXO_MSG_ACK, f, 4u);
}

static void send_glove_state(exo_core_t *c, uint32_t now_us)
{
    int64_t f[3];
    f[0] = c->glove_requested;
    f[1] = c->glove_on;
    f[2] = c->glove_switched_once ? (int64_t)((uint32_t)(now_us - c->glove_last_switch_us) / 1000u)
                                  : (int64_t)EXO_GLOVE_NEVER_SWITCHED;
    queue_fields(c, EXO_MSG_GLOVE_STATE, f, 3u);
}

static void send_link_stats(exo_core_t *c)
{
    int64_t f[7];
    f[0] = c->dec.stats.frames_ok;
    f[1] = c->dec.stats.err_crc;
    f[2] = c->dec.stats.err_framing;
    f[3] = c->dec.stats.err_length;
    f[4] = c->dec.stats.err_version;
    f[5] = c->dec.stats.err_unknown_type;
    f[6] = c->tx_dropped;
    queue_fields(c, EXO_MSG_LINK_STATS, f, 7u);
}

/* Queue a FAULT frame when the mode or a reported fault flag changed since the last one. */
static void report_faults(exo_core_t *c)
{
    uint16_t now_flags = (uint16_t)(c->faults & EXO_FAULT_REPORTED_MASK);
    if (now_flags != c->reported_faults || c->mode != c->reported_mode) {
        int64_t f[3];
        f[0] = c->faults;
        f[1] = (uint16_t)(now_flags & (uint16_t)~c->reported_faults);
        f[2] = c->mode;
        queue_fields(c, EXO_MSG_FAULT, f, 3u);
        c->reported_faults = now_flags;
        c->reported_mode = c->mode;
    }
}

static void zero_torque(exo_core_t *c)
{
    unsigned j;
    for (j = 0; j < EXO_NUM_JOINTS; j++) {
        c->applied[j] = 0;
    }
}

static void update_outputs(exo_core_t *c)
{
    c->motors_enabled = (uint8_t)(c->mode == EXO_MODE_ENABLED);
    if (!c->motors_enabled) {
        zero_torque(c);
    }
}

static void glove_set_output(exo_core_t *c, uint8_t on, uint32_t now_us)
{
    c->glove_on = on;
    c->glove_last_switch_us = now_us;
    c->glove_switched_once = 1u;
    send_glove_state(c, now_us);
}

/* Follow the requested glove state, at most one switch per glove_min_switch_ms. */
static void glove_try_switch(exo_core_t *c, uint32_t now_us)
{
    if (c->glove_on == c->glove_requested) {
        return;
    }
    if (!c->glove_switched_once ||
        (uint32_t)(now_us - c->glove_last_switch_us) >= c->params.glove_min_switch_ms * 1000u) {
        glove_set_output(c, c->glove_requested, now_us);
    }
}

static int16_t clamp_command(int32_t v, int32_t limit, int *clamped)
{
    if (v > limit) {
        *clamped = 1;
        return (int16_t)limit;
    }
    if (v < -limit) {
        *clamped = 1;
        return (int16_t)(-limit);
    }
    return (int16_t)v;
}

static void handle_param(exo_core_t *c, const exo_frame_t *fr, const int64_t *f)
{
    uint8_t id = (uint8_t)f[0];
    uint8_t index = (uint8_t)f[1];
    int32_t v = (int32_t)f[2];
    exo_params_t *p = &c->params;
    switch (id) {
    case EXO_PARAM_WATCHDOG_TIMEOUT_MS:
        if (index != 0u || v < 5 || v > 1000) {
            send_ack(c, fr, EXO_ACK_BAD_VALUE, (int32_t)p->watchdog_timeout_ms);
            return;
        }
        p->watchdog_timeout_ms = (uint32_t)v;
        send_ack(c, fr, EXO_ACK_OK, v);
        return;
    case EXO_PARAM_TORQUE_LIMIT: {
        int clamped = 0;
        if (index >= EXO_NUM_JOINTS) {
            send_ack(c, fr, EXO_ACK_BAD_VALUE, 0);
            return;
        }
        if (v < 0 || v > 32767) {
            send_ack(c, fr, EXO_ACK_BAD_VALUE, p->torque_limit[index]);
            return;
        }
        p->torque_limit[index] = v;
        /* a lowered limit takes effect on the torque being applied now */
        c->applied[index] = clamp_command(c->applied[index], v, &clamped);
        send_ack(c, fr, EXO_ACK_OK, v);
        return;
    }
    case EXO_PARAM_GLOVE_MIN_SWITCH_MS:
        if (index != 0u || v < 0 || v > 10000) {
            send_ack(c, fr, EXO_ACK_BAD_VALUE, (int32_t)p->glove_min_switch_ms);
            return;
        }
        p->glove_min_switch_ms = (uint32_t)v;
        send_ack(c, fr, EXO_ACK_OK, v);
        return;
    case EXO_PARAM_STATE_DECIMATION:
        if (index != 0u || v < 1 || v > 100) {
            send_ack(c, fr, EXO_ACK_BAD_VALUE, (int32_t)p->state_decimation);
            return;
        }
        p->state_decimation = (uint32_t)v;
        send_ack(c, fr, EXO_ACK_OK, v);
        return;
    case EXO_PARAM_GLOVE_OFF_ON_ESTOP:
        if (index != 0u || v < 0 || v > 1) {
            send_ack(c, fr, EXO_ACK_BAD_VALUE, (int32_t)p->glove_off_on_estop);
            return;
        }
        p->glove_off_on_estop = (uint32_t)v;
        send_ack(c, fr, EXO_ACK_OK, v);
        return;
    default:
        send_ack(c, fr, EXO_ACK_UNKNOWN_PARAM, 0);
        return;
    }
}

static void handle_frame(exo_core_t *c, const exo_frame_t *fr, uint32_t now_us)
{
    int64_t f[EXO_MAX_FIELDS];
    unsigned j;
    if (exo_unpack_fields(fr->type, fr->payload, fr->len, f) < 0) {
        return; /* cannot happen: the decoder checked the payload size */
    }
    switch (fr->type) {
    case EXO_MSG_HEARTBEAT:
        c->last_feed_us = now_us;
        break;
    case EXO_MSG_TORQUE_CMD:
        c->last_feed_us = now_us;
        c->last_cmd_seq = fr->seq;
        if (c->mode == EXO_MODE_ENABLED) {
            int clamped = 0;
            for (j = 0; j < EXO_NUM_JOINTS; j++) {
                c->applied[j] = clamp_command((int32_t)f[j], c->params.torque_limit[j], &clamped);
            }
            if (clamped) {
                c->faults |= EXO_FAULT_LIMIT;
            } else {
                c->faults &= (uint16_t)~EXO_FAULT_LIMIT;
            }
        }
        break;
    case EXO_MSG_GLOVE_CMD:
        if (f[0] > 1) {
            send_ack(c, fr, EXO_ACK_BAD_VALUE, c->glove_on);
            break;
        }
        if (f[0] == 1 && c->mode == EXO_MODE_ESTOP && c->params.glove_off_on_estop) {
            send_ack(c, fr, EXO_ACK_REFUSED_ESTOP, c->glove_on);
            break;
        }
        c->glove_requested = (uint8_t)f[0];
        glove_try_switch(c, now_us);
        /* detail 1: the switch waits for glove_min_switch_ms */
        send_ack(c, fr, EXO_ACK_OK, c->glove_on != c->glove_requested);
        break;
    case EXO_MSG_ENABLE:
        if (c->mode == EXO_MODE_ESTOP) {
            send_ack(c, fr, EXO_ACK_REFUSED_ESTOP, c->faults);
        } else if (c->faults & EXO_FAULT_HW) {
            send_ack(c, fr, EXO_ACK_REFUSED_FAULT, c->faults);
        } else {
            if (c->mode != EXO_MODE_ENABLED) {
                zero_torque(c); /* no stale command survives a re-enable */
                c->faults &= (uint16_t)~EXO_FAULT_LIMIT;
            }
            c->mode = EXO_MODE_ENABLED;
            c->faults &= (uint16_t)~(EXO_FAULT_WATCHDOG | EXO_FAULT_OVERRUN);
            c->last_feed_us = now_us;
            send_ack(c, fr, EXO_ACK_OK, 0);
        }
        break;
    case EXO_MSG_DISABLE:
        if (c->mode == EXO_MODE_ENABLED) {
            c->mode = EXO_MODE_DISABLED;
        }
        update_outputs(c);
        send_ack(c, fr, EXO_ACK_OK, 0);
        break;
    case EXO_MSG_ESTOP:
        c->mode = EXO_MODE_ESTOP;
        c->faults |= EXO_FAULT_ESTOP;
        update_outputs(c);
        if (c->params.glove_off_on_estop) {
            c->glove_requested = 0u;
            if (c->glove_on) {
                glove_set_output(c, 0u, now_us); /* safety overrides glove_min_switch_ms */
            }
        }
        send_ack(c, fr, EXO_ACK_OK, 0);
        break;
    case EXO_MSG_ESTOP_RESET:
        if ((uint32_t)f[0] != EXO_RESET_MAGIC) {
            send_ack(c, fr, EXO_ACK_BAD_VALUE, 0);
            break;
        }
        if (c->mode == EXO_MODE_ESTOP) {
            c->mode = EXO_MODE_DISABLED;
        }
        c->faults &= (uint16_t)~(EXO_FAULT_ESTOP | EXO_FAULT_HW | EXO_FAULT_WATCHDOG | EXO_FAULT_OVERRUN);
        send_ack(c, fr, EXO_ACK_OK, 0);
        break;
    case EXO_MSG_PARAM_SET:
        handle_param(c, fr, f);
        break;
    case EXO_MSG_VERSION_REQUEST:
        send_version(c);
        break;
    default:
        break; /* device -> host types never pass the device's decoder */
    }
    update_outputs(c);
    report_faults(c);
}

void exo_core_init(exo_core_t *c, const exo_params_t *params, uint32_t build_id, uint32_t control_period_us,
                   uint32_t now_us)
{
    memset(c, 0, sizeof(*c));
    exo_decoder_init(&c->dec, EXO_ACCEPT_HOST_TO_DEVICE);
    if (params != NULL) {
        c->params = *params;
    } else {
        exo_params_default(&c->params);
    }
    c->build_id = build_id;
    c->control_period_us = control_period_us;
    c->mode = EXO_MODE_DISABLED;
    c->reported_mode = EXO_MODE_DISABLED;
    c->last_feed_us = now_us;
    c->prev_tick_us = now_us;
    send_version(c);
}

void exo_core_rx(exo_core_t *c, const uint8_t *data, size_t n, uint32_t now_us)
{
    exo_frame_t fr;
    size_t i;
    for (i = 0; i < n; i++) {
        if (exo_decoder_push(&c->dec, data[i], &fr) == EXO_RX_FRAME) {
            handle_frame(c, &fr, now_us);
        }
    }
}

void exo_core_tick(exo_core_t *c, uint32_t now_us, const int32_t counts[EXO_NUM_JOINTS], uint8_t hw_status)
{
    int64_t f[13];
    uint32_t dt_us = (uint32_t)(now_us - c->prev_tick_us);
    unsigned j;

    if (hw_status & (EXO_HW_DRIVER_FAULT | EXO_HW_ENCODER_FAULT)) {
        c->faults |= EXO_FAULT_HW;
    }
    if (hw_status & EXO_HW_OVERRUN) {
        c->faults |= EXO_FAULT_OVERRUN;
    }
    if (c->mode == EXO_MODE_ENABLED && (c->faults & EXO_FAULT_HW)) {
        c->mode = EXO_MODE_DISABLED;
    }
    if (c->mode == EXO_MODE_ENABLED &&
        (uint32_t)(now_us - c->last_feed_us) > c->params.watchdog_timeout_ms * 1000u) {
        c->mode = EXO_MODE_DISABLED;
        c->faults |= EXO_FAULT_WATCHDOG;
    }
    update_outputs(c);
    glove_try_switch(c, now_us);
    report_faults(c);

    f[0] = now_us;
    for (j = 0; j < EXO_NUM_JOINTS; j++) {
        int64_t v = 0;
        if (c->have_prev && dt_us > 0u) {
            v = ((int64_t)counts[j] - (int64_t)c->prev_counts[j]) * 1000000 / (int64_t)dt_us; /* truncates */
            if (v > 2147483647LL) v = 2147483647LL;
            if (v < -2147483647LL - 1) v = -2147483647LL - 1;
        }
        f[1 + j] = counts[j];
        f[4 + j] = v;
        f[7 + j] = c->applied[j];
        c->prev_counts[j] = counts[j];
    }
    f[10] = c->last_cmd_seq;
    f[11] = c->mode;
    f[12] = c->faults;
    c->prev_tick_us = now_us;
    c->have_prev = 1u;
    c->tick_count++;

    if (c->tick_count % c->params.state_decimation == 0u) {
        queue_fields(c, EXO_MSG_JOINT_STATE, f, 13u);
    }
    if (c->tick_count % EXO_GLOVE_STATE_EVERY_TICKS == 0u) {
        send_glove_state(c, now_us);
    }
    if (c->tick_count % EXO_LINK_STATS_EVERY_TICKS == 0u) {
        send_link_stats(c);
    }
}

size_t exo_core_tx_read(exo_core_t *c, uint8_t *buf, size_t cap)
{
    size_t n = c->tx_len < cap ? c->tx_len : cap;
    if (n == 0u) {
        return 0u;
    }
    memcpy(buf, c->tx, n);
    memmove(c->tx, &c->tx[n], c->tx_len - n);
    c->tx_len = (uint16_t)(c->tx_len - n);
    return n;
}
