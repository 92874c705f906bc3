/*
 * exo_core.h - hardware-independent device logic of the exoskeleton's Arduino Due.
 *
 * The board layer (firmware/exo_due/exo_due.ino) feeds received bytes to
 * exo_core_rx(), calls exo_core_tick() once per control period with the encoder counts,
 * writes the outputs (exo_core_t.applied, motors_enabled, glove_on) to the hardware and
 * sends what exo_core_tx_read() returns. Semantics (state machine, watchdog, e-stop
 * latch, torque limits, glove switching, fault flags): src/exo_hw_bridge/doc/protocol.md.
 * The emulated device runs this core too, built from these sources as a host library
 * (firmware/host/exo_host.c adds its access functions; exo_hw_bridge/firmware_core.py
 * calls it through ctypes); test_vectors/scenarios.txt records its transcript.
 *
 * Not reentrant: call all functions from one context (the sketch calls them from loop()).
 */
#ifndef EXO_CORE_H
#define EXO_CORE_H

#include <stddef.h>
#include <stdint.h>

#include "exo_protocol.h"

#ifdef __cplusplus
extern "C" {
#endif

#define EXO_NUM_JOINTS 3u

#define EXO_FW_MAJOR 1u
#define EXO_FW_MINOR 0u
#define EXO_FW_PATCH 0u

/* Device modes (FAULT.mode, JOINT_STATE.mode). */
enum { EXO_MODE_DISABLED = 0, EXO_MODE_ENABLED = 1, EXO_MODE_ESTOP = 2 };

/* Fault flags (u16). */
#define EXO_FAULT_ESTOP 0x0001u    /* e-stop latched; only ESTOP_RESET clears it */
#define EXO_FAULT_WATCHDOG 0x0002u /* watchdog tripped; cleared by ENABLE or ESTOP_RESET */
#define EXO_FAULT_LIMIT 0x0004u    /* the last torque command was clamped (status) */
#define EXO_FAULT_HW 0x0008u       /* board reported driver/encoder fault; latched until ESTOP_RESET */
#define EXO_FAULT_OVERRUN 0x0010u  /* board reported a missed control tick; cleared by ENABLE/RESET */
/* Flags whose change triggers a FAULT message (LIMIT rides on every JOINT_STATE only). */
#define EXO_FAULT_REPORTED_MASK (EXO_FAULT_ESTOP | EXO_FAULT_WATCHDOG | EXO_FAULT_HW | EXO_FAULT_OVERRUN)

/* Board status bits passed to exo_core_tick(). */
#define EXO_HW_DRIVER_FAULT 0x01u
#define EXO_HW_ENCODER_FAULT 0x02u
#define EXO_HW_OVERRUN 0x04u

/* ACK result codes. */
enum {
    EXO_ACK_OK = 0,
    EXO_ACK_REFUSED_ESTOP = 1,
    EXO_ACK_BAD_VALUE = 2,
    EXO_ACK_UNKNOWN_PARAM = 3,
    EXO_ACK_REFUSED_FAULT = 4
};

/* PARAM_SET ids: value ranges and defaults in exo_core.c / protocol.md. */
enum {
    EXO_PARAM_WATCHDOG_TIMEOUT_MS = 1,
    EXO_PARAM_TORQUE_LIMIT = 2,
    EXO_PARAM_GLOVE_MIN_SWITCH_MS = 3,
    EXO_PARAM_STATE_DECIMATION = 4,
    EXO_PARAM_GLOVE_OFF_ON_ESTOP = 5
};

#define EXO_RESET_MAGIC 0x54455352u /* "RSET" as little-endian bytes */
#define EXO_GLOVE_NEVER_SWITCHED 0xFFFFFFFFu
#define EXO_GLOVE_STATE_EVERY_TICKS 50u
#define EXO_LINK_STATS_EVERY_TICKS 500u
#define EXO_TX_CAPACITY 512u

typedef struct {
    uint32_t watchdog_timeout_ms;             /* 5..1000, default 50 */
    int32_t torque_limit[EXO_NUM_JOINTS];     /* driver counts, 0..32767 */
    uint32_t glove_min_switch_ms;             /* 0..10000, default 500 */
    uint32_t state_decimation;                /* 1..100, default 1 */
    uint32_t glove_off_on_estop;              /* 0/1, default 1 */
} exo_params_t;

typedef struct {
    exo_decoder_t dec;
    exo_params_t params;
    uint32_t build_id;
    uint32_t control_period_us;

    /* outputs for the board layer */
    int16_t applied[EXO_NUM_JOINTS]; /* driver counts actually commanded */
    uint8_t motors_enabled;
    uint8_t glove_on;

    uint8_t mode;
    uint16_t faults;
    uint16_t reported_faults;
    uint8_t reported_mode;
    uint32_t last_feed_us;
    uint16_t last_cmd_seq;

    uint8_t glove_requested;
    uint8_t glove_switched_once;
    uint32_t glove_last_switch_us;

    int32_t prev_counts[EXO_NUM_JOINTS];
    uint32_t prev_tick_us;
    uint8_t have_prev;
    uint32_t tick_count;

    uint16_t tx_seq;
    uint8_t tx[EXO_TX_CAPACITY];
    uint16_t tx_len;
    uint32_t tx_dropped;
} exo_core_t;

/* Default parameters: torque limits in driver counts (robot.yaml 40/40/20 N m at
 * 10 N m per driver unit and 1000 counts per unit). */
void exo_params_default(exo_params_t *p);

/* Reset to boot state (DISABLED, no faults) and queue a FIRMWARE_VERSION frame. */
void exo_core_init(exo_core_t *c, const exo_params_t *params, uint32_t build_id, uint32_t control_period_us,
                   uint32_t now_us);
/* Feed received bytes; complete frames are handled at once (acks queued, e-stop applied). */
void exo_core_rx(exo_core_t *c, const uint8_t *data, size_t n, uint32_t now_us);
/* One control period: encoder counts (3), board status bits (EXO_HW_*). */
void exo_core_tick(exo_core_t *c, uint32_t now_us, const int32_t counts[EXO_NUM_JOINTS], uint8_t hw_status);
/* Copy up to cap queued bytes to buf and remove them from the queue; returns the count. */
size_t exo_core_tx_read(exo_core_t *c, uint8_t *buf, size_t cap);

#ifdef __cplusplus
}
#endif
#endif /* EXO_CORE_H */
