/*
 * test_main.c - host tests of the firmware core (make test).
 *
 * Usage: exo_test <vectors dir>   (src/exo_hw_bridge/test_vectors)
 *  1. the shared codec vectors (vectors.txt): CRC, COBS, every valid frame byte for byte
 *     in both directions, every invalid frame rejected with the expected error kind;
 *  2. the shared device scenarios (scenarios.txt, recorded from this core as the emulated
 *     device runs it): the core must queue exactly the same bytes and set the same outputs;
 *  3. behaviour tests of the core: watchdog, e-stop latch, torque limits, glove
 *     switching, parameters, hardware faults, velocity, transmit queue;
 *  4. a decoder fuzz run (10^6 noise bytes with valid frames interleaved).
 * Last line: "N passed, M failed"; exit status 1 if any test failed.
 */
#include <inttypes.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "exo_core.h"
#include "exo_protocol.h"

/* ------------------------------------------------------------------ test bookkeeping */
static unsigned n_passed;
static unsigned n_failed;
static int case_failed;
static const char *case_name;

static void case_begin(const char *name)
{
    case_name = name;
    case_failed = 0;
}

static void case_end(void)
{
    if (case_failed) {
        n_failed++;
    } else {
        n_passed++;
    }
}

static void check(int cond, const char *fmt, ...)
{
    if (!cond) {
        va_list ap;
        if (!case_failed) {
            printf("FAIL %s\n", case_name);
        }
        case_failed = 1;
        printf("     ");
        va_start(ap, fmt);
        vprintf(fmt, ap);
        va_end(ap);
        printf("\n");
    }
}

/* ------------------------------------------------------------------ small helpers */
static char *read_file(const char *path)
{
    FILE *f = fopen(path, "rb");
    long size;
    char *buf;
    if (f == NULL) {
        return NULL;
    }
    if (fseek(f, 0, SEEK_END) != 0 || (size = ftell(f)) < 0 || fseek(f, 0, SEEK_SET) != 0) {
        fclose(f);
        return NULL;
    }
    buf = malloc((size_t)size + 1u);
    if (buf == NULL || fread(buf, 1, (size_t)size, f) != (size_t)size) {
        free(buf);
        fclose(f);
        return NULL;
    }
    buf[size] = '\0';
    fclose(f);
    return buf;
}

/* Value of "key=" in a space-separated record, copied to out; 0 if absent. */
static int field(const char *line, const char *key, char *out, size_t cap)
{
    size_t klen = strlen(key);
    const char *p = line;
    while (*p != '\0') {
        while (*p == ' ') {
            p++;
        }
        if (strncmp(p, key, klen) == 0 && p[klen] == '=') {
            size_t n = 0;
            p += klen + 1u;
            while (p[n] != '\0' && p[n] != ' ' && p[n] != '\n' && p[n] != '\r') {
                n++;
            }
            if (n + 1u > cap) {
                return 0;
            }
            memcpy(out, p, n);
            out[n] = '\0';
            return 1;
        }
        while (*p != '\0' && *p != ' ') {
            p++;
        }
    }
    return 0;
}

static int hexval(char c)
{
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    return -1;
}

/* Hex string ("-" = empty) to bytes; returns the length or -1. */
static long unhex(const char *s, uint8_t *out, size_t cap)
{
    size_t n = strlen(s);
    size_t i;
    if (strcmp(s, "-") == 0) {
        return 0;
    }
    if (n % 2u != 0u || n / 2u > cap) {
        return -1;
    }
    for (i = 0; i < n / 2u; i++) {
        int hi = hexval(s[2u * i]);
        int lo = hexval(s[2u * i + 1u]);
        if (hi < 0 || lo < 0) {
            return -1;
        }
        out[i] = (uint8_t)(hi * 16 + lo);
    }
    return (long)(n / 2u);
}

/* Comma-separated integers ("-" = none); returns the count or -1. */
static int parse_ints(const char *s, int64_t *out, int cap)
{
    int n = 0;
    char *end;
    if (strcmp(s, "-") == 0) {
        return 0;
    }
    while (*s != '\0') {
        if (n >= cap) {
            return -1;
        }
        out[n++] = strtoll(s, &end, 10);
        if (end == s) {
            return -1;
        }
        s = (*end == ',') ? end + 1 : end;
    }
    return n;
}

static void to_hex(const uint8_t *data, size_t n, char *out)
{
    static const char digits[] = "0123456789abcdef";
    size_t i;
    for (i = 0; i < n; i++) {
        out[2u * i] = digits[data[i] >> 4];
        out[2u * i + 1u] = digits[data[i] & 0x0Fu];
    }
    out[2u * n] = '\0';
}

static uint32_t stats_total_errors(const exo_rx_stats_t *s)
{
    return s->err_crc + s->err_framing + s->err_length + s->err_version + s->err_unknown_type;
}

static uint32_t stats_error_of_kind(const exo_rx_stats_t *s, const char *kind)
{
    if (strcmp(kind, "crc") == 0) return s->err_crc;
    if (strcmp(kind, "framing") == 0) return s->err_framing;
    if (strcmp(kind, "length") == 0) return s->err_length;
    if (strcmp(kind, "version") == 0) return s->err_version;
    if (strcmp(kind, "unknown_type") == 0) return s->err_unknown_type;
    return 0xFFFFFFFFu;
}

/* Feed bytes to a decoder, collecting up to cap frames; returns the number collected. */
static unsigned decode_all(exo_decoder_t *dec, const uint8_t *data, size_t n, exo_frame_t *frames, unsigned cap)
{
    unsigned got = 0;
    size_t i;
    exo_frame_t fr;
    for (i = 0; i < n; i++) {
        if (exo_decoder_push(dec, data[i], &fr) == EXO_RX_FRAME) {
            if (got < cap) {
                frames[got] = fr;
            }
            got++;
        }
    }
    return got;
}

/* ------------------------------------------------------------------ 1. codec vectors */
#define LINE_MAX_CHARS 4096
#define BIN_MAX 1024

static void vector_crc(const char *line)
{
    char hex[LINE_MAX_CHARS];
    char crc_hex[16];
    uint8_t data[BIN_MAX];
    long n;
    case_begin(line);
    check(field(line, "data", hex, sizeof(hex)) && field(line, "crc", crc_hex, sizeof(crc_hex)), "malformed record");
    n = unhex(hex, data, sizeof(data));
    check(n >= 0, "bad hex");
    if (n >= 0) {
        uint32_t want = (uint32_t)strtoul(crc_hex, NULL, 16);
        uint32_t got = exo_crc32(data, (size_t)n);
        check(got == want, "crc %08" PRIx32 " != %08" PRIx32, got, want);
    }
    case_end();
}

static void vector_cobs(const char *line)
{
    char raw_hex[LINE_MAX_CHARS];
    char enc_hex[LINE_MAX_CHARS];
    uint8_t raw[BIN_MAX];
    uint8_t enc[BIN_MAX];
    uint8_t out[BIN_MAX];
    long nraw;
    long nenc;
    case_begin("cobs vector");
    check(field(line, "raw", raw_hex, sizeof(raw_hex)) && field(line, "enc", enc_hex, sizeof(enc_hex)),
          "malformed record");
    nraw = unhex(raw_hex, raw, sizeof(raw));
    nenc = unhex(enc_hex, enc, sizeof(enc));
    check(nraw >= 0 && nenc >= 0, "bad hex");
    if (nraw >= 0 && nenc >= 0) {
        size_t m = exo_cobs_encode(raw, (size_t)nraw, out);
        int d;
        check(m == (size_t)nenc && memcmp(out, enc, m) == 0, "encode of %s differs", raw_hex);
        d = exo_cobs_decode(enc, (size_t)nenc, out, sizeof(out));
        check(d == (int)nraw && memcmp(out, raw, (size_t)nraw) == 0, "decode of %s differs", enc_hex);
    }
    case_end();
}

static void vector_valid(const char *line)
{
    char name[128];
    char type_name[64];
    char seq_s[16];
    char fields_s[LINE_MAX_CHARS];
    char payload_hex[LINE_MAX_CHARS];
    char wire_hex[LINE_MAX_CHARS];
    uint8_t payload[BIN_MAX];
    uint8_t wire[BIN_MAX];
    uint8_t out[EXO_MAX_WIRE];
    int64_t want_fields[EXO_MAX_FIELDS];
    int64_t got_fields[EXO_MAX_FIELDS];
    exo_frame_t frames[2];
    exo_decoder_t dec;
    const exo_msg_desc_t *d;
    long npay;
    long nwire;
    int nf;
    unsigned got;
    uint16_t seq;
    if (!field(line, "name", name, sizeof(name))) {
        strcpy(name, "?");
    }
    case_begin(line);
    if (!(field(line, "type", type_name, sizeof(type_name)) && field(line, "seq", seq_s, sizeof(seq_s)) &&
          field(line, "fields", fields_s, sizeof(fields_s)) && field(line, "payload", payload_hex, sizeof(payload_hex)) &&
          field(line, "wire", wire_hex, sizeof(wire_hex)))) {
        check(0, "malformed record");
        case_end();
        return;
    }
    d = exo_msg_desc_by_name(type_name);
    npay = unhex(payload_hex, payload, sizeof(payload));
    nwire = unhex(wire_hex, wire, sizeof(wire));
    nf = parse_ints(fields_s, want_fields, (int)EXO_MAX_FIELDS);
    seq = (uint16_t)strtoul(seq_s, NULL, 10);
    if (d == NULL || npay < 0 || nwire < 0 || nf < 0) {
        check(0, "unknown type or bad hex/fields");
        case_end();
        return;
    }
    /* encode: fields -> wire, byte for byte */
    {
        size_t n = exo_encode_fields(d->type, seq, want_fields, (unsigned)nf, out);
        char got_hex[2u * EXO_MAX_WIRE + 1u];
        to_hex(out, n, got_hex);
        check(n == (size_t)nwire && memcmp(out, wire, n) == 0, "encoded %s", got_hex);
        check(exo_pack_fields(d->type, want_fields, (unsigned)nf, out) == (int)npay &&
                  memcmp(out, payload, (size_t)npay) == 0,
              "payload differs");
    }
    /* decode: wire -> one frame with these header fields and values, no error */
    exo_decoder_init(&dec, EXO_ACCEPT_ANY);
    got = decode_all(&dec, wire, (size_t)nwire, frames, 2u);
    check(got == 1u, "decoded %u frames", got);
    check(stats_total_errors(&dec.stats) == 0u, "decoder counted errors");
    if (got == 1u) {
        int i;
        check(frames[0].type == d->type && frames[0].seq == seq && frames[0].version == EXO_PROTOCOL_VERSION,
              "header differs");
        check(frames[0].len == (uint8_t)npay && memcmp(frames[0].payload, payload, (size_t)npay) == 0,
              "payload differs");
        check(exo_unpack_fields(frames[0].type, frames[0].payload, frames[0].len, got_fields) == nf, "unpack count");
        for (i = 0; i < nf; i++) {
            check(got_fields[i] == want_fields[i], "field %d: %" PRId64 " != %" PRId64, i, got_fields[i],
                  want_fields[i]);
        }
    }
    /* the directional decoders: the device takes only host->device types, the host the rest */
    exo_decoder_init(&dec, d->type < 0x80u ? EXO_ACCEPT_HOST_TO_DEVICE : EXO_ACCEPT_DEVICE_TO_HOST);
    check(decode_all(&dec, wire, (size_t)nwire, frames, 2u) == 1u, "own-direction decoder rejected it");
    exo_decoder_init(&dec, d->type < 0x80u ? EXO_ACCEPT_DEVICE_TO_HOST : EXO_ACCEPT_HOST_TO_DEVICE);
    check(decode_all(&dec, wire, (size_t)nwire, frames, 2u) == 0u && dec.stats.err_unknown_type == 1u,
          "other-direction decoder accepted it");
    case_end();
}

static void vector_invalid(const char *line)
{
    char error[32];
    char wire_hex[LINE_MAX_CHARS];
    uint8_t wire[BIN_MAX];
    exo_frame_t frames[2];
    exo_decoder_t dec;
    long nwire;
    case_begin(line);
    if (!(field(line, "error", error, sizeof(error)) && field(line, "wire", wire_hex, sizeof(wire_hex)))) {
        check(0, "malformed record");
        case_end();
        return;
    }
    nwire = unhex(wire_hex, wire, sizeof(wire));
    check(nwire >= 0, "bad hex");
    if (nwire >= 0) {
        exo_decoder_init(&dec, EXO_ACCEPT_ANY);
        check(decode_all(&dec, wire, (size_t)nwire, frames, 2u) == 0u, "a frame was accepted");
        check(stats_error_of_kind(&dec.stats, error) == 1u && stats_total_errors(&dec.stats) == 1u,
              "errors crc=%" PRIu32 " framing=%" PRIu32 " length=%" PRIu32 " version=%" PRIu32
              " unknown_type=%" PRIu32 ", want one %s",
              dec.stats.err_crc, dec.stats.err_framing, dec.stats.err_length, dec.stats.err_version,
              dec.stats.err_unknown_type, error);
    }
    case_end();
}

static unsigned run_vectors(const char *dir)
{
    char path[1024];
    char *text;
    char *line;
    unsigned records = 0;
    snprintf(path, sizeof(path), "%s/vectors.txt", dir);
    text = read_file(path);
    case_begin("vectors.txt readable");
    check(text != NULL, "cannot read %s", path);
    case_end();
    if (text == NULL) {
        return 0;
    }
    for (line = strtok(text, "\n"); line != NULL; line = strtok(NULL, "\n")) {
        if (strncmp(line, "crc ", 4) == 0) {
            vector_crc(line);
        } else if (strncmp(line, "cobs ", 5) == 0) {
            vector_cobs(line);
        } else if (strncmp(line, "valid ", 6) == 0) {
            vector_valid(line);
        } else if (strncmp(line, "invalid ", 8) == 0) {
            vector_invalid(line);
        } else {
            continue;
        }
        records++;
    }
    free(text);
    return records;
}

/* ------------------------------------------------------------------ 2. device scenarios */
/*
 * scenarios.txt records (see generate_scenarios.py):
 *   scenario name=<id> period_us=<u32> build_id=<u32> [params=<wd>,<l0>,<l1>,<l2>,<glove_ms>,<dec>,<goe>] t=<us>
 *   rx t=<us> wire=<hex>
 *   tick t=<us> counts=<i32>,<i32>,<i32> hw=<u8>
 *   expect tx=<hex|-> applied=<a0>,<a1>,<a2> motors=<0|1> glove=<0|1> mode=<m> faults=<f>
 * "expect" compares the bytes the core queued since the previous expect and its outputs.
 */
static exo_core_t scen_core;

static unsigned run_scenarios(const char *dir)
{
    char path[1024];
    char *text;
    char *line;
    char buf[LINE_MAX_CHARS];
    static uint8_t bin[4096];
    static uint8_t tx[8192];
    size_t tx_len = 0;
    unsigned n_scen = 0;
    int in_case = 0;
    unsigned step = 0;
    snprintf(path, sizeof(path), "%s/scenarios.txt", dir);
    text = read_file(path);
    case_begin("scenarios.txt readable");
    check(text != NULL, "cannot read %s", path);
    case_end();
    if (text == NULL) {
        return 0;
    }
    for (line = strtok(text, "\n"); line != NULL; line = strtok(NULL, "\n")) {
        uint32_t t = 0;
        if (field(line, "t", buf, sizeof(buf))) {
            t = (uint32_t)strtoul(buf, NULL, 10);
        }
        if (strncmp(line, "scenario ", 9) == 0) {
            exo_params_t params;
            int64_t pv[7];
            uint32_t period;
            uint32_t build;
            if (in_case) {
                case_end();
            }
            case_begin(line);
            in_case = 1;
            n_scen++;
            step = 0;
            exo_params_default(&params);
            if (field(line, "params", buf, sizeof(buf))) {
                check(parse_ints(buf, pv, 7) == 7, "params needs 7 values");
                params.watchdog_timeout_ms = (uint32_t)pv[0];
                params.torque_limit[0] = (int32_t)pv[1];
                params.torque_limit[1] = (int32_t)pv[2];
                params.torque_limit[2] = (int32_t)pv[3];
                params.glove_min_switch_ms = (uint32_t)pv[4];
                params.state_decimation = (uint32_t)pv[5];
                params.glove_off_on_estop = (uint32_t)pv[6];
            }
            check(field(line, "period_us", buf, sizeof(buf)), "no period_us");
            period = (uint32_t)strtoul(buf, NULL, 10);
            check(field(line, "build_id", buf, sizeof(buf)), "no build_id");
            build = (uint32_t)strtoul(buf, NULL, 10);
            exo_core_init(&scen_core, &params, build, period, t);
            tx_len = 0;
        } else if (!in_case) {
            continue;
        } else if (strncmp(line, "rx ", 3) == 0) {
            long n;
            check(field(line, "wire", buf, sizeof(buf)), "rx without wire");
            n = unhex(buf, bin, sizeof(bin));
            check(n >= 0, "bad rx hex");
            if (n > 0) {
                exo_core_rx(&scen_core, bin, (size_t)n, t);
            }
        } else if (strncmp(line, "tick ", 5) == 0) {
            int64_t cv[3] = {0, 0, 0};
            int32_t counts[EXO_NUM_JOINTS];
            unsigned hw = 0;
            if (field(line, "counts", buf, sizeof(buf))) {
                check(parse_ints(buf, cv, 3) == 3, "counts needs 3 values");
            }
            if (field(line, "hw", buf, sizeof(buf))) {
                hw = (unsigned)strtoul(buf, NULL, 10);
            }
            counts[0] = (int32_t)cv[0];
            counts[1] = (int32_t)cv[1];
            counts[2] = (int32_t)cv[2];
            exo_core_tick(&scen_core, t, counts, (uint8_t)hw);
        } else if (strncmp(line, "expect ", 7) == 0) {
            long want_n;
            int64_t av[3];
            char got_hex[2u * sizeof(tx) + 1u];
            step++;
            /* drain in small pieces, as the sketch does with the USB buffer */
            for (;;) {
                size_t got = exo_core_tx_read(&scen_core, &tx[tx_len], tx_len + 7u < sizeof(tx) ? 7u : sizeof(tx) - tx_len);
                tx_len += got;
                if (got == 0u) {
                    break;
                }
            }
            check(field(line, "tx", buf, sizeof(buf)), "expect without tx");
            want_n = unhex(buf, bin, sizeof(bin));
            to_hex(tx, tx_len, got_hex);
            check(want_n == (long)tx_len && memcmp(bin, tx, tx_len) == 0, "step %u: tx %s, want %s", step, got_hex,
                  buf);
            if (field(line, "applied", buf, sizeof(buf)) && parse_ints(buf, av, 3) == 3) {
                check(scen_core.applied[0] == av[0] && scen_core.applied[1] == av[1] && scen_core.applied[2] == av[2],
                      "step %u: applied %d,%d,%d", step, scen_core.applied[0], scen_core.applied[1],
                      scen_core.applied[2]);
            }
            if (field(line, "motors", buf, sizeof(buf))) {
                check(scen_core.motors_enabled == strtoul(buf, NULL, 10), "step %u: motors %u", step,
                      scen_core.motors_enabled);
            }
            if (field(line, "glove", buf, sizeof(buf))) {
                check(scen_core.glove_on == strtoul(buf, NULL, 10), "step %u: glove %u", step, scen_core.glove_on);
            }
            if (field(line, "mode", buf, sizeof(buf))) {
                check(scen_core.mode == strtoul(buf, NULL, 10), "step %u: mode %u", step, scen_core.mode);
            }
            if (field(line, "faults", buf, sizeof(buf))) {
                check(scen_core.faults == strtoul(buf, NULL, 10), "step %u: faults %u", step, scen_core.faults);
            }
            tx_len = 0;
        }
    }
    if (in_case) {
        case_end();
    }
    free(text);
    return n_scen;
}

/* ------------------------------------------------------------------ 3. behaviour tests */
#define MAX_TX_FRAMES 64

typedef struct {
    exo_frame_t f[MAX_TX_FRAMES];
    unsigned n;
} frames_t;

static exo_core_t core;
static exo_decoder_t host_dec;

/* Frames the host has received from the core since the last drain(): the newest
 * MAX_TX_FRAMES, as the host would keep them (every tick() collects, so the core's
 * transmit queue never overflows in the behaviour tests, as on the board). */
static frames_t host_log;

static void collect(void)
{
    uint8_t buf[EXO_TX_CAPACITY];
    size_t n = exo_core_tx_read(&core, buf, sizeof(buf));
    size_t i;
    exo_frame_t fr;
    for (i = 0; i < n; i++) {
        if (exo_decoder_push(&host_dec, buf[i], &fr) == EXO_RX_FRAME) {
            if (host_log.n == MAX_TX_FRAMES) {
                memmove(&host_log.f[0], &host_log.f[1], (MAX_TX_FRAMES - 1u) * sizeof(exo_frame_t));
                host_log.n--;
            }
            host_log.f[host_log.n++] = fr;
        }
    }
}

static void drain(frames_t *out)
{
    collect();
    *out = host_log;
    host_log.n = 0;
}

static const exo_frame_t *find(const frames_t *fr, uint8_t type)
{
    unsigned i;
    for (i = 0; i < fr->n && i < MAX_TX_FRAMES; i++) {
        if (fr->f[i].type == type) {
            return &fr->f[i];
        }
    }
    return NULL;
}

static unsigned count_type(const frames_t *fr, uint8_t type)
{
    unsigned i;
    unsigned k = 0;
    for (i = 0; i < fr->n && i < MAX_TX_FRAMES; i++) {
        k += fr->f[i].type == type;
    }
    return k;
}

static uint16_t host_seq;

static void send(uint8_t type, const int64_t *fields, unsigned nfields, uint32_t now_us)
{
    uint8_t wire[EXO_MAX_WIRE];
    size_t n = exo_encode_fields(type, host_seq++, fields, nfields, wire);
    exo_core_rx(&core, wire, n, now_us);
}

static void send_empty(uint8_t type, uint32_t now_us)
{
    send(type, NULL, 0u, now_us);
}

static void send_torque(int64_t a, int64_t b, int64_t c, uint32_t now_us)
{
    int64_t f[3];
    f[0] = a;
    f[1] = b;
    f[2] = c;
    send(EXO_MSG_TORQUE_CMD, f, 3u, now_us);
}

static void send_one(uint8_t type, int64_t v, uint32_t now_us)
{
    send(type, &v, 1u, now_us);
}

static void send_param(int64_t id, int64_t index, int64_t value, uint32_t now_us)
{
    int64_t f[3];
    f[0] = id;
    f[1] = index;
    f[2] = value;
    send(EXO_MSG_PARAM_SET, f, 3u, now_us);
}

static const int32_t zero_counts[EXO_NUM_JOINTS] = {0, 0, 0};

static void tick(uint32_t now_us)
{
    exo_core_tick(&core, now_us, zero_counts, 0u);
    collect();
}

/* Fields of the last frame of a type, or 0 fields if none. */
static int last_fields(const frames_t *fr, uint8_t type, int64_t *f)
{
    int i;
    for (i = (int)(fr->n < MAX_TX_FRAMES ? fr->n : MAX_TX_FRAMES) - 1; i >= 0; i--) {
        if (fr->f[i].type == type) {
            return exo_unpack_fields(type, fr->f[i].payload, fr->f[i].len, f);
        }
    }
    return 0;
}

static void fresh_core(uint32_t now_us)
{
    frames_t fr;
    exo_core_init(&core, NULL, 0xABCDu, 2000u, now_us);
    exo_decoder_init(&host_dec, EXO_ACCEPT_DEVICE_TO_HOST);
    host_seq = 0;
    host_log.n = 0;
    drain(&fr);
}

static void test_boot(void)
{
    frames_t fr;
    int64_t f[EXO_MAX_FIELDS];
    case_begin("boot: FIRMWARE_VERSION seq 0, DISABLED, motors off, torque ignored");
    exo_core_init(&core, NULL, 0x12345678u, 2000u, 0u);
    exo_decoder_init(&host_dec, EXO_ACCEPT_DEVICE_TO_HOST);
    host_log.n = 0;
    drain(&fr);
    check(fr.n == 1u && fr.f[0].type == EXO_MSG_FIRMWARE_VERSION && fr.f[0].seq == 0u, "no version frame first");
    check(last_fields(&fr, EXO_MSG_FIRMWARE_VERSION, f) == 6 && f[0] == 1 && f[1] == EXO_FW_MAJOR &&
              f[4] == 0x12345678 && f[5] == 2000,
          "version fields");
    check(core.mode == EXO_MODE_DISABLED && !core.motors_enabled && core.faults == 0u, "boot state");
    send_torque(1000, 1000, 1000, 100u);
    tick(2000u);
    drain(&fr);
    check(core.applied[0] == 0 && core.applied[1] == 0 && core.applied[2] == 0, "torque applied while disabled");
    check(last_fields(&fr, EXO_MSG_JOINT_STATE, f) == 13 && f[7] == 0 && f[10] == 0 && f[11] == EXO_MODE_DISABLED,
          "joint state of a disabled device");
    check(fr.f[0].seq == 1u, "second device frame has seq 1");
    case_end();
}

static void test_enable_and_limits(void)
{
    frames_t fr;
    int64_t f[EXO_MAX_FIELDS];
    case_begin("limits: commands clamp per joint to +-limit, LIMIT flag follows the last command");
    fresh_core(0u);
    send_empty(EXO_MSG_ENABLE, 10u);
    drain(&fr);
    check(last_fields(&fr, EXO_MSG_ACK, f) == 4 && f[1] == EXO_MSG_ENABLE && f[2] == EXO_ACK_OK, "enable ack");
    check(core.mode == EXO_MODE_ENABLED && core.motors_enabled, "not enabled");
    send_torque(1500, -3999, 2000, 20u);
    check(core.applied[0] == 1500 && core.applied[1] == -3999 && core.applied[2] == 2000, "in-range passed through");
    check(!(core.faults & EXO_FAULT_LIMIT), "limit flag on in-range command");
    send_torque(32767, -32768, -2001, 30u);
    check(core.applied[0] == 4000 && core.applied[1] == -4000 && core.applied[2] == -2000, "clamped %d %d %d",
          core.applied[0], core.applied[1], core.applied[2]);
    check(core.faults & EXO_FAULT_LIMIT, "limit flag off after clamping");
    tick(2000u);
    drain(&fr);
    check(last_fields(&fr, EXO_MSG_JOINT_STATE, f) == 13 && f[7] == 4000 && f[8] == -4000 && f[9] == -2000 &&
              (f[12] & EXO_FAULT_LIMIT) && f[10] == 2,
          "joint state reports applied and limit flag");
    check(find(&fr, EXO_MSG_FAULT) == NULL, "LIMIT must not raise a FAULT frame");
    send_param(EXO_PARAM_TORQUE_LIMIT, 1, 1000, 2100u);
    check(core.applied[1] == -1000, "lowered limit not applied at once: %d", core.applied[1]);
    send_torque(0, 0, 0, 2200u);
    check(!(core.faults & EXO_FAULT_LIMIT), "limit flag stays on");
    case_end();
}

static void test_watchdog(void)
{
    frames_t fr;
    int64_t f[EXO_MAX_FIELDS];
    uint32_t t;
    case_begin("watchdog: trips when no TORQUE_CMD/HEARTBEAT for > 50 ms: zero torque, motors off, FAULT");
    fresh_core(0u);
    send_empty(EXO_MSG_ENABLE, 0u);
    send_torque(1000, 1000, 1000, 1000u);
    drain(&fr);
    for (t = 2000u; t <= 51000u; t += 2000u) {
        tick(t);
    }
    drain(&fr);
    check(core.mode == EXO_MODE_ENABLED && core.applied[0] == 1000, "tripped before 50 ms");
    check(find(&fr, EXO_MSG_FAULT) == NULL, "fault frame before the trip");
    tick(51000u); /* exactly 50 ms after the command: not yet */
    check(core.mode == EXO_MODE_ENABLED, "tripped at exactly 50 ms");
    tick(51001u);
    drain(&fr);
    check(core.mode == EXO_MODE_DISABLED && !core.motors_enabled, "not tripped at 50.001 ms");
    check(core.applied[0] == 0 && core.applied[1] == 0 && core.applied[2] == 0, "torque not zeroed");
    check(core.faults & EXO_FAULT_WATCHDOG, "no watchdog flag");
    check(last_fields(&fr, EXO_MSG_FAULT, f) == 3 && f[1] == EXO_FAULT_WATCHDOG && f[2] == EXO_MODE_DISABLED,
          "FAULT frame with raised=WATCHDOG");
    send_torque(1000, 1000, 1000, 52000u);
    check(core.applied[0] == 0, "a late command re-applied torque without ENABLE");
    send_empty(EXO_MSG_ENABLE, 53000u);
    check(core.mode == EXO_MODE_ENABLED && !(core.faults & EXO_FAULT_WATCHDOG) && core.applied[0] == 0,
          "ENABLE clears the watchdog flag and starts from zero torque");
    case_end();

    case_begin("watchdog: HEARTBEAT feeds it; PARAM_SET changes the timeout");
    fresh_core(0u);
    send_param(EXO_PARAM_WATCHDOG_TIMEOUT_MS, 0, 100, 0u);
    drain(&fr);
    check(last_fields(&fr, EXO_MSG_ACK, f) == 4 && f[2] == EXO_ACK_OK && f[3] == 100, "param ack");
    send_empty(EXO_MSG_ENABLE, 0u);
    for (t = 2000u; t <= 300000u; t += 2000u) {
        if (t % 90000u == 0u) {
            send_empty(EXO_MSG_HEARTBEAT, t);
        }
        tick(t);
    }
    check(core.mode == EXO_MODE_ENABLED, "tripped although heartbeats came every 90 ms");
    tick(370001u);
    check(core.mode == EXO_MODE_DISABLED && (core.faults & EXO_FAULT_WATCHDOG), "no trip 100.001 ms after feed");
    check(core.params.watchdog_timeout_ms == 100u, "param not stored");
    send_param(EXO_PARAM_WATCHDOG_TIMEOUT_MS, 0, 4, 371000u);
    drain(&fr);
    check(last_fields(&fr, EXO_MSG_ACK, f) == 4 && f[2] == EXO_ACK_BAD_VALUE && f[3] == 100 &&
              core.params.watchdog_timeout_ms == 100u,
          "out-of-range timeout accepted");
    case_end();

    case_begin("watchdog: survives the u32 microsecond clock wrapping");
    fresh_core(0xFFFF0000u);
    send_empty(EXO_MSG_ENABLE, 0xFFFF0000u);
    tick(0xFFFF0000u + 40000u); /* wraps past 2^32 */
    check(core.mode == EXO_MODE_ENABLED, "tripped early across the wrap");
    tick(0xFFFF0000u + 50001u);
    check(core.mode == EXO_MODE_DISABLED, "no trip across the wrap");
    case_end();
}

static void test_estop(void)
{
    frames_t fr;
    int64_t f[EXO_MAX_FIELDS];
    uint32_t t;
    case_begin("e-stop: latches zero torque until ESTOP_RESET with the magic; ENABLE refused meanwhile");
    fresh_core(0u);
    send_empty(EXO_MSG_ENABLE, 0u);
    send_torque(3000, -3000, 1500, 100u);
    send_empty(EXO_MSG_ESTOP, 200u);
    drain(&fr);
    check(last_fields(&fr, EXO_MSG_ACK, f) == 4 && f[1] == EXO_MSG_ESTOP && f[2] == EXO_ACK_OK, "estop ack");
    check(last_fields(&fr, EXO_MSG_FAULT, f) == 3 && f[1] == EXO_FAULT_ESTOP && f[2] == EXO_MODE_ESTOP, "FAULT");
    check(core.mode == EXO_MODE_ESTOP && !core.motors_enabled && core.applied[0] == 0 && core.applied[1] == 0 &&
              core.applied[2] == 0,
          "not in safe state");
    for (t = 2000u; t < 200000u; t += 2000u) {
        send_torque(3000, -3000, 1500, t - 1000u);
        send_empty(EXO_MSG_HEARTBEAT, t - 500u);
        tick(t);
    }
    check(core.mode == EXO_MODE_ESTOP && core.applied[0] == 0 && !core.motors_enabled, "latch released by traffic");
    send_empty(EXO_MSG_ENABLE, 200100u);
    drain(&fr);
    check(last_fields(&fr, EXO_MSG_ACK, f) == 4 && f[1] == EXO_MSG_ENABLE && f[2] == EXO_ACK_REFUSED_ESTOP &&
              (f[3] & EXO_FAULT_ESTOP),
          "ENABLE not refused");
    send_empty(EXO_MSG_DISABLE, 200200u);
    check(core.mode == EXO_MODE_ESTOP, "DISABLE released the latch");
    send_one(EXO_MSG_ESTOP_RESET, 0x12345678, 200300u);
    drain(&fr);
    check(last_fields(&fr, EXO_MSG_ACK, f) == 4 && f[2] == EXO_ACK_BAD_VALUE && core.mode == EXO_MODE_ESTOP,
          "reset with a wrong magic released the latch");
    send_one(EXO_MSG_ESTOP_RESET, EXO_RESET_MAGIC, 200400u);
    drain(&fr);
    check(last_fields(&fr, EXO_MSG_ACK, f) == 4 && f[1] == EXO_MSG_ESTOP_RESET && f[2] == EXO_ACK_OK, "reset ack");
    check(core.mode == EXO_MODE_DISABLED && core.faults == 0u && core.applied[0] == 0, "reset goes to DISABLED");
    check(last_fields(&fr, EXO_MSG_FAULT, f) == 3 && f[0] == 0 && f[2] == EXO_MODE_DISABLED, "FAULT after reset");
    send_empty(EXO_MSG_ENABLE, 200500u);
    send_torque(100, 200, 300, 200600u);
    check(core.mode == EXO_MODE_ENABLED && core.applied[2] == 300, "cannot enable after reset");
    case_end();

    case_begin("e-stop: from DISABLED too, and glove off at once");
    fresh_core(0u);
    send_one(EXO_MSG_GLOVE_CMD, 1, 0u);
    check(core.glove_on == 1u, "glove not on");
    send_empty(EXO_MSG_ESTOP, 1000u); /* 1 ms after switching on: overrides glove_min_switch_ms */
    check(core.mode == EXO_MODE_ESTOP && core.glove_on == 0u && core.glove_requested == 0u, "glove still on");
    send_one(EXO_MSG_GLOVE_CMD, 1, 2000u);
    drain(&fr);
    check(last_fields(&fr, EXO_MSG_ACK, f) == 4 && f[1] == EXO_MSG_GLOVE_CMD && f[2] == EXO_ACK_REFUSED_ESTOP &&
              core.glove_on == 0u,
          "glove switched on in e-stop");
    case_end();
}

static void test_glove(void)
{
    frames_t fr;
    int64_t f[EXO_MAX_FIELDS];
    uint32_t t;
    case_begin("glove: switches at once, a second switch waits glove_min_switch_ms (500 ms)");
    fresh_core(0u);
    send_one(EXO_MSG_GLOVE_CMD, 1, 1000u);
    drain(&fr);
    check(core.glove_on == 1u, "not switched on");
    check(last_fields(&fr, EXO_MSG_ACK, f) == 4 && f[2] == EXO_ACK_OK && f[3] == 0, "ack detail 0");
    check(last_fields(&fr, EXO_MSG_GLOVE_STATE, f) == 3 && f[0] == 1 && f[1] == 1 && f[2] == 0, "glove state");
    send_one(EXO_MSG_GLOVE_CMD, 0, 101000u);
    drain(&fr);
    check(core.glove_on == 1u, "switched off 100 ms after on");
    check(last_fields(&fr, EXO_MSG_ACK, f) == 4 && f[2] == EXO_ACK_OK && f[3] == 1, "ack detail 1 (deferred)");
    for (t = 102000u; t < 501000u; t += 2000u) {
        tick(t);
    }
    check(core.glove_on == 1u, "switched before 500 ms");
    tick(502000u);
    check(core.glove_on == 0u, "not switched after 500 ms");
    send_one(EXO_MSG_GLOVE_CMD, 2, 503000u);
    drain(&fr);
    check(last_fields(&fr, EXO_MSG_ACK, f) == 4 && f[2] == EXO_ACK_BAD_VALUE && core.glove_requested == 0u,
          "glove value 2 accepted");
    case_end();
}

static void test_params_and_hw(void)
{
    frames_t fr;
    int64_t f[EXO_MAX_FIELDS];
    unsigned i;
    case_begin("params: every id validated, unknown id refused, state unchanged on refusal");
    fresh_core(0u);
    {
        const int64_t bad[][3] = {{EXO_PARAM_WATCHDOG_TIMEOUT_MS, 0, 1001}, {EXO_PARAM_WATCHDOG_TIMEOUT_MS, 1, 50},
                                  {EXO_PARAM_TORQUE_LIMIT, 3, 10},          {EXO_PARAM_TORQUE_LIMIT, 0, -1},
                                  {EXO_PARAM_TORQUE_LIMIT, 0, 32768},       {EXO_PARAM_GLOVE_MIN_SWITCH_MS, 0, 10001},
                                  {EXO_PARAM_STATE_DECIMATION, 0, 0},       {EXO_PARAM_STATE_DECIMATION, 0, 101},
                                  {EXO_PARAM_GLOVE_OFF_ON_ESTOP, 0, 2}};
        exo_params_t before = core.params;
        for (i = 0; i < sizeof(bad) / sizeof(bad[0]); i++) {
            send_param(bad[i][0], bad[i][1], bad[i][2], 10u);
            drain(&fr);
            check(last_fields(&fr, EXO_MSG_ACK, f) == 4 && f[2] == EXO_ACK_BAD_VALUE, "bad value %u accepted", i);
        }
        check(memcmp(&before, &core.params, sizeof(before)) == 0, "a refused PARAM_SET changed a parameter");
    }
    send_param(99, 0, 1, 20u);
    drain(&fr);
    check(last_fields(&fr, EXO_MSG_ACK, f) == 4 && f[2] == EXO_ACK_UNKNOWN_PARAM, "unknown id");
    send_param(EXO_PARAM_STATE_DECIMATION, 0, 5, 30u);
    drain(&fr);
    for (i = 1; i <= 20u; i++) {
        tick(i * 2000u);
    }
    drain(&fr);
    check(count_type(&fr, EXO_MSG_JOINT_STATE) == 4u, "decimation 5: %u states in 20 ticks",
          count_type(&fr, EXO_MSG_JOINT_STATE));
    case_end();

    case_begin("hardware fault: disables, refuses ENABLE, latched until ESTOP_RESET");
    fresh_core(0u);
    send_empty(EXO_MSG_ENABLE, 0u);
    send_torque(500, 500, 500, 100u);
    exo_core_tick(&core, 2000u, zero_counts, EXO_HW_DRIVER_FAULT);
    drain(&fr);
    check(core.mode == EXO_MODE_DISABLED && (core.faults & EXO_FAULT_HW) && core.applied[0] == 0, "not disabled");
    check(last_fields(&fr, EXO_MSG_FAULT, f) == 3 && (f[1] & EXO_FAULT_HW), "no FAULT frame");
    tick(4000u);
    send_empty(EXO_MSG_ENABLE, 4100u);
    drain(&fr);
    check(last_fields(&fr, EXO_MSG_ACK, f) == 4 && f[2] == EXO_ACK_REFUSED_FAULT && core.mode == EXO_MODE_DISABLED,
          "ENABLE accepted with a HW fault");
    send_one(EXO_MSG_ESTOP_RESET, EXO_RESET_MAGIC, 4200u);
    send_empty(EXO_MSG_ENABLE, 4300u);
    check(core.mode == EXO_MODE_ENABLED && core.faults == 0u, "reset did not clear the HW fault");
    case_end();
}

static void test_velocity_and_seq(void)
{
    frames_t fr;
    int64_t f[EXO_MAX_FIELDS];
    int32_t c1[EXO_NUM_JOINTS] = {100, -50, 7};
    int32_t c2[EXO_NUM_JOINTS] = {110, -70, 8};
    unsigned i;
    case_begin("joint state: counts, velocity = dcounts * 1e6 / dt_us truncated, device time");
    fresh_core(0u);
    exo_core_tick(&core, 2000u, c1, 0u);
    exo_core_tick(&core, 5000u, c2, 0u); /* dt 3000 us */
    drain(&fr);
    check(last_fields(&fr, EXO_MSG_JOINT_STATE, f) == 13, "no state");
    check(f[0] == 5000 && f[1] == 110 && f[2] == -70 && f[3] == 8, "time/counts");
    check(f[4] == 3333 && f[5] == -6666 && f[6] == 333, "velocity %" PRId64 " %" PRId64 " %" PRId64, f[4], f[5],
          f[6]);
    case_end();

    case_begin("transmit queue: overflow drops whole frames, counted, sequence gap visible");
    fresh_core(0u);
    for (i = 1; i <= 20u; i++) {
        exo_core_tick(&core, i * 2000u, zero_counts, 0u); /* 20 x 51-byte JOINT_STATE > 512-byte queue */
    }
    check(core.tx_dropped == 10u, "tx_dropped %" PRIu32, core.tx_dropped);
    drain(&fr);
    check(fr.n == 10u && fr.f[0].seq == 1u && fr.f[9].seq == 10u && host_dec.stats.frames_ok == 11u &&
              stats_total_errors(&host_dec.stats) == 0u,
          "queue content corrupted by overflow");
    tick(42000u);
    drain(&fr);
    check(fr.n == 1u && fr.f[0].seq == 21u, "next frame seq %u, want 21", fr.n ? fr.f[0].seq : 0u);
    case_end();

    case_begin("link stats every 500 ticks, glove state every 50");
    fresh_core(0u);
    {
        unsigned states = 0;
        unsigned gloves = 0;
        unsigned stats = 0;
        for (i = 1; i <= 1000u; i++) {
            tick(i * 2000u);
            drain(&fr);
            states += count_type(&fr, EXO_MSG_JOINT_STATE);
            gloves += count_type(&fr, EXO_MSG_GLOVE_STATE);
            stats += count_type(&fr, EXO_MSG_LINK_STATS);
        }
        check(states == 1000u && gloves == 20u && stats == 2u, "%u %u %u", states, gloves, stats);
    }
    case_end();
}

/* ------------------------------------------------------------------ 4. decoder fuzz */
static uint64_t rng_state = 0x9E3779B97F4A7C15ull;

static uint32_t rnd(void)
{
    rng_state ^= rng_state << 13;
    rng_state ^= rng_state >> 7;
    rng_state ^= rng_state << 17;
    return (uint32_t)(rng_state >> 16);
}

static void test_fuzz(void)
{
    const size_t total = 1000000u;
    static uint8_t stream[1600000];
    static uint16_t want_seq[40000];
    static int16_t want_val[40000];
    size_t n = 0;
    size_t noise = 0;
    unsigned planted = 0;
    unsigned recovered = 0;
    unsigned wrong = 0;
    exo_decoder_t dec;
    exo_frame_t fr;
    size_t i;
    case_begin("fuzz: 10^6 noise bytes (random, bit flips, truncations), every planted frame recovered, no false frame");
    while (noise < total && n + 2u * (EXO_MAX_WIRE + 300u) < sizeof(stream)) {
        uint32_t kind = rnd() % 6u;
        uint8_t wire[EXO_MAX_WIRE + 300u];
        size_t m = 0;
        size_t k;
        int64_t f[3];
        f[0] = (int16_t)rnd();
        f[1] = (int16_t)rnd();
        f[2] = (int16_t)rnd();
        if (kind == 0u) { /* random bytes */
            m = 1u + rnd() % 64u;
            for (k = 0; k < m; k++) {
                wire[k] = (uint8_t)rnd();
            }
        } else if (kind == 1u) { /* one flipped bit */
            m = exo_encode_fields(EXO_MSG_TORQUE_CMD, (uint16_t)rnd(), f, 3u, wire);
            k = 1u + rnd() % (m - 2u);
            wire[k] ^= (uint8_t)(1u << (rnd() % 8u));
            if (wire[k] == 0u) {
                wire[k] = 0x55u; /* a flip to 0x00 only splits the frame; keep it a corruption */
            }
        } else if (kind == 2u) { /* truncated: no closing delimiter, the next 0x00 ends it */
            m = exo_encode_fields(EXO_MSG_TORQUE_CMD, (uint16_t)rnd(), f, 3u, wire);
            m = 2u + rnd() % (m - 3u);
        } else if (kind == 3u || kind == 4u) { /* valid CRC, wrong version / wrong length byte */
            uint8_t raw[EXO_MAX_FRAME];
            uint8_t plen = 6u;
            raw[0] = kind == 3u ? (uint8_t)(2u + rnd() % 254u) : (uint8_t)EXO_PROTOCOL_VERSION;
            raw[1] = EXO_MSG_TORQUE_CMD;
            exo_put_u16(&raw[2], (uint16_t)rnd());
            raw[4] = kind == 3u ? plen : (uint8_t)(7u + rnd() % 249u);
            for (k = 0; k < plen; k++) {
                raw[5u + k] = (uint8_t)rnd();
            }
            exo_put_u32(&raw[5u + plen], exo_crc32(raw, 5u + plen));
            wire[0] = 0u;
            m = 1u + exo_cobs_encode(raw, 9u + plen, &wire[1]);
            wire[m++] = 0u;
        } else { /* oversize: a long run without a delimiter */
            m = EXO_MAX_ENCODED + 1u + rnd() % 200u;
            for (k = 0; k < m; k++) {
                wire[k] = (uint8_t)(1u + rnd() % 255u);
            }
        }
        for (k = 0; k < m; k++) {
            stream[n++] = wire[k];
        }
        noise += m;
        /* then a valid frame that must come through */
        if (planted < 40000u) {
            int16_t v = (int16_t)((int32_t)(rnd() % 65535u) - 32767);
            f[0] = v;
            f[1] = (int16_t)planted;
            f[2] = -v;
            want_seq[planted] = (uint16_t)planted;
            want_val[planted] = v;
            m = exo_encode_fields(EXO_MSG_TORQUE_CMD, (uint16_t)planted, f, 3u, wire);
            memcpy(&stream[n], wire, m);
            n += m;
            planted++;
        }
    }
    exo_decoder_init(&dec, EXO_ACCEPT_ANY);
    for (i = 0; i < n; i++) {
        if (exo_decoder_push(&dec, stream[i], &fr) == EXO_RX_FRAME) {
            int64_t f[3];
            if (fr.type == EXO_MSG_TORQUE_CMD && exo_unpack_fields(fr.type, fr.payload, fr.len, f) == 3 &&
                recovered < planted && fr.seq == want_seq[recovered] && f[0] == want_val[recovered] &&
                f[1] == (int16_t)recovered && f[2] == -want_val[recovered]) {
                recovered++;
            } else {
                wrong++;
            }
        }
    }
    printf("     fuzz: %zu noise bytes in %zu, %u planted, %u recovered, %u false; errors crc %" PRIu32 " framing %" PRIu32
           " length %" PRIu32 " version %" PRIu32 " unknown_type %" PRIu32 "\n",
           noise, n, planted, recovered, wrong, dec.stats.err_crc, dec.stats.err_framing, dec.stats.err_length,
           dec.stats.err_version, dec.stats.err_unknown_type);
    check(recovered == planted, "recovered %u of %u", recovered, planted);
    check(wrong == 0u, "%u false frames accepted", wrong);
    check(dec.stats.err_crc > 0u && dec.stats.err_framing > 0u && dec.stats.err_length > 0u &&
              dec.stats.err_version > 0u,
          "an error kind was never exercised");
    case_end();
}

int main(int argc, char **argv)
{
    const char *dir = argc > 1 ? argv[1] : "../src/exo_hw_bridge/test_vectors";
    unsigned nv;
    unsigned ns;
    nv = run_vectors(dir);
    case_begin("vectors.txt has records");
    check(nv >= 80u, "only %u records", nv);
    case_end();
    ns = run_scenarios(dir);
    case_begin("scenarios.txt has scenarios");
    check(ns >= 5u, "only %u scenarios", ns);
    case_end();
    test_boot();
    test_enable_and_limits();
    test_watchdog();
    test_estop();
    test_glove();
    test_params_and_hw();
    test_velocity_and_seq();
    test_fuzz();
    printf("vectors: %u records, scenarios: %u\n", nv, ns);
    printf("%u passed, %u failed\n", n_passed, n_failed);
    return n_failed == 0u ? 0 : 1;
}
