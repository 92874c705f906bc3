/*
 * exo_due.ino - Arduino Due board layer of the exoskeleton firmware (Teng, Gull, Bai 2020, II.C).
 *
 * A thin binding of the hardware-independent core (firmware/core, tested on the host by
 * `make -C firmware test`) to the Due: SerialUSB (native USB port) for the link, the TC3
 * timer for the 500 Hz control tick, interrupt-driven quadrature decoding of the three
 * joint encoders, PWM + DIR + ENABLE outputs to the three motor drivers, a digital output
 * switching the BioServo glove, and driver-fault / power-sense inputs.
 * All protocol and safety logic (watchdog, e-stop latch, torque limits, glove switching,
 * fault flags) lives in exo_core.c; this file only moves numbers between it and the pins.
 *
 * NOT COMPILED IN THIS REPOSITORY: there is no Arduino SAM core in the package registries.
 * Build with the Arduino IDE / arduino-cli (core arduino:sam) after `make -C firmware sketch`,
 * which stages this file and the core sources into build/exo_due/ (see firmware/README.md).
 * The pin map below is an assumption to be checked against the actual wiring.
 *
 * The red emergency button cuts motor power in hardware (the paper); the sketch senses the
 * power rail and reports its loss as EXO_HW_DRIVER_FAULT, which disables the motors and is
 * latched until the host sends ESTOP_RESET.
 */
#include <Arduino.h>

extern "C" {
#include "src/exo_core.h"
}

/* ---- configuration (check against the wiring) ---------------------------------------- */
static const uint32_t CONTROL_PERIOD_US = 2000u; /* 500 Hz, doc/protocol.md section 9 */
static const uint32_t BUILD_ID = 0x00000000u;   /* set to a git hash prefix when building */

/* Driver scale: |command| of EXO_DRIVER_FULL_SCALE_COUNTS driver counts = 100 % PWM duty.
 * With bridge.yaml's 1000 counts per driver unit and robot.yaml's 10 N m per unit this is
 * 100 N m of joint torque at full duty; calibrate against the drivers' current setting. */
static const int32_t EXO_DRIVER_FULL_SCALE_COUNTS = 10000;
static const uint32_t PWM_BITS = 12u; /* analogWriteResolution: 0..4095 */

static const uint8_t PIN_PWM[EXO_NUM_JOINTS] = {6, 7, 8};      /* PWM outputs to the drivers */
static const uint8_t PIN_DIR[EXO_NUM_JOINTS] = {22, 24, 26};   /* direction */
static const uint8_t PIN_EN[EXO_NUM_JOINTS] = {23, 25, 27};    /* driver enable, active high */
static const uint8_t PIN_FAULT[EXO_NUM_JOINTS] = {28, 29, 32}; /* driver fault, active low */
static const uint8_t PIN_ENC_A[EXO_NUM_JOINTS] = {2, 4, 9};    /* encoder channel A */
static const uint8_t PIN_ENC_B[EXO_NUM_JOINTS] = {3, 5, 10};   /* encoder channel B */
static const uint8_t PIN_GLOVE = 30;                           /* BioServo glove on/off */
static const uint8_t PIN_POWER_SENSE = 31;                     /* motor rail present (high) */

/* ---- encoders: x4 quadrature decoding in pin-change interrupts ---------------------- */
static volatile int32_t enc_count[EXO_NUM_JOINTS];
static volatile uint8_t enc_state[EXO_NUM_JOINTS];
static volatile uint8_t enc_error; /* an impossible transition (both channels changed) */

/* index: (previous AB << 2) | current AB -> step; 2 marks an invalid double transition */
static const int8_t QDEC_TABLE[16] = {0, 1, -1, 2, -1, 0, 2, 1, 1, 2, 0, -1, 2, -1, 1, 0};

static inline void encoder_update(uint8_t j)
{
    uint8_t ab = (uint8_t)((digitalRead(PIN_ENC_A[j]) << 1) | digitalRead(PIN_ENC_B[j]));
    int8_t step = QDEC_TABLE[(enc_state[j] << 2) | ab];
    if (step == 2) {
        enc_error = 1u;
    } else {
        enc_count[j] += step;
    }
    enc_state[j] = ab;
}
static void enc0(void) { encoder_update(0); }
static void enc1(void) { encoder_update(1); }
static void enc2(void) { encoder_update(2); }

/* ---- control tick: TC3 (TC1 channel 0) at 1 / CONTROL_PERIOD_US ---------------------- */
static volatile uint32_t ticks_pending;

void TC3_Handler(void)
{
    TC_GetStatus(TC1, 0); /* clears the interrupt */
    ticks_pending++;
}

static void start_tick_timer(void)
{
    pmc_set_writeprotect(false);
    pmc_enable_periph_clk(ID_TC3);
    TC_Configure(TC1, 0, TC_CMR_WAVE | TC_CMR_WAVSEL_UP_RC | TC_CMR_TCCLKS_TIMER_CLOCK4); /* MCK/128 */
    TC_SetRC(TC1, 0, (VARIANT_MCK / 128u) / (1000000u / CONTROL_PERIOD_US));
    TC_Start(TC1, 0);
    TC1->TC_CHANNEL[0].TC_IER = TC_IER_CPCS;
    TC1->TC_CHANNEL[0].TC_IDR = ~TC_IER_CPCS;
    NVIC_EnableIRQ(TC3_IRQn);
}

/* ---- core binding ------------------------------------------------------------------- */
static exo_core_t core;

static void write_outputs(void)
{
    uint8_t j;
    for (j = 0; j < EXO_NUM_JOINTS; j++) {
        int32_t cmd = core.motors_enabled ? core.applied[j] : 0;
        int32_t mag = cmd < 0 ? -cmd : cmd;
        if (mag > EXO_DRIVER_FULL_SCALE_COUNTS) {
            mag = EXO_DRIVER_FULL_SCALE_COUNTS;
        }
        digitalWrite(PIN_DIR[j], cmd < 0 ? LOW : HIGH);
        analogWrite(PIN_PWM[j], (uint32_t)(((uint32_t)mag * ((1u << PWM_BITS) - 1u)) / EXO_DRIVER_FULL_SCALE_COUNTS));
        digitalWrite(PIN_EN[j], core.motors_enabled ? HIGH : LOW);
    }
    digitalWrite(PIN_GLOVE, core.glove_on ? HIGH : LOW);
}

void setup(void)
{
    uint8_t j;
    analogWriteResolution(PWM_BITS);
    for (j = 0; j < EXO_NUM_JOINTS; j++) {
        pinMode(PIN_EN[j], OUTPUT);
        digitalWrite(PIN_EN[j], LOW); /* motors disabled from the first instruction */
        pinMode(PIN_DIR[j], OUTPUT);
        analogWrite(PIN_PWM[j], 0);
        pinMode(PIN_FAULT[j], INPUT_PULLUP);
        pinMode(PIN_ENC_A[j], INPUT_PULLUP);
        pinMode(PIN_ENC_B[j], INPUT_PULLUP);
        enc_state[j] = (uint8_t)((digitalRead(PIN_ENC_A[j]) << 1) | digitalRead(PIN_ENC_B[j]));
    }
    pinMode(PIN_GLOVE, OUTPUT);
    digitalWrite(PIN_GLOVE, LOW);
    pinMode(PIN_POWER_SENSE, INPUT);
    attachInterrupt(digitalPinToInterrupt(PIN_ENC_A[0]), enc0, CHANGE);
    attachInterrupt(digitalPinToInterrupt(PIN_ENC_B[0]), enc0, CHANGE);
    attachInterrupt(digitalPinToInterrupt(PIN_ENC_A[1]), enc1, CHANGE);
    attachInterrupt(digitalPinToInterrupt(PIN_ENC_B[1]), enc1, CHANGE);
    attachInterrupt(digitalPinToInterrupt(PIN_ENC_A[2]), enc2, CHANGE);
    attachInterrupt(digitalPinToInterrupt(PIN_ENC_B[2]), enc2, CHANGE);

    SerialUSB.begin(921600); /* the rate is ignored by the native USB port */
    exo_core_init(&core, NULL, BUILD_ID, CONTROL_PERIOD_US, micros());
    write_outputs();
    start_tick_timer();
}

void loop(void)
{
    uint8_t buf[64];
    size_t n = 0;
    uint32_t now = micros();

    /* receive: everything the USB buffer holds */
    while (SerialUSB.available() > 0 && n < sizeof(buf)) {
        buf[n++] = (uint8_t)SerialUSB.read();
    }
    if (n > 0u) {
        exo_core_rx(&core, buf, n, now);
        write_outputs(); /* an ESTOP or DISABLE takes effect now, not at the next tick */
    }

    /* control tick */
    if (ticks_pending > 0u) {
        int32_t counts[EXO_NUM_JOINTS];
        uint8_t hw = 0;
        uint8_t j;
        noInterrupts();
        hw = ticks_pending > 1u ? EXO_HW_OVERRUN : 0u; /* a tick was missed */
        ticks_pending = 0;
        for (j = 0; j < EXO_NUM_JOINTS; j++) {
            counts[j] = enc_count[j];
        }
        if (enc_error) {
            hw |= EXO_HW_ENCODER_FAULT;
            enc_error = 0;
        }
        interrupts();
        for (j = 0; j < EXO_NUM_JOINTS; j++) {
            if (digitalRead(PIN_FAULT[j]) == LOW) {
                hw |= EXO_HW_DRIVER_FAULT;
            }
        }
        if (digitalRead(PIN_POWER_SENSE) == LOW) {
            hw |= EXO_HW_DRIVER_FAULT; /* red button pressed: motor power is cut */
        }
        exo_core_tick(&core, micros(), counts, hw);
        write_outputs();
    }

    /* transmit: only while a host has the port open, so a closed port never blocks loop() */
    if (SerialUSB) {
        n = exo_core_tx_read(&core, buf, sizeof(buf));
        if (n > 0u) {
            SerialUSB.write(buf, n);
        }
    }
}
