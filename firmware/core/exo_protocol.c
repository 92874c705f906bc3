/* exo_protocol.c - codec of the exoskeleton link: CRC-32, COBS, frames, decoder.
 * See exo_protocol.h and src/exo_hw_bridge/doc/protocol.md. */
#include "exo_protocol.h"

#include <string.h>

/* CRC-32/ISO-HDLC, reflected, four bits at a time (64 bytes of table instead of 1 KiB:
 * at ~30 kB/s the Due spends well under 1 % of its cycles here). */
static const uint32_t crc32_nibble[16] = {
    0x00000000u, 0x1DB71064u, 0x3B6E20C8u, 0x26D930ACu, 0x76DC4190u, 0x6B6B51F4u, 0x4DB26158u, 0x5005713Cu,
    0xEDB88320u, 0xF00F9344u, 0xD6D6A3E8u, 0xCB61B38Cu, 0x9B64C2B0u, 0x86D3D2D4u, 0xA00AE278u, 0xBDBDF21Cu};

uint32_t exo_crc32(const uint8_t *data, size_t len)
{
    uint32_t crc = 0xFFFFFFFFu;
    size_t i;
    for (i = 0; i < len; i++) {
        crc ^= data[i];
        crc = (crc >> 4) ^ crc32_nibble[crc & 0x0Fu];
        crc = (crc >> 4) ^ crc32_nibble[crc & 0x0Fu];
    }
    return crc ^ 0xFFFFFFFFu;
}

size_t exo_cobs_encode(const uint8_t *src, size_t len, uint8_t *dst)
{
    size_t code_at = 0; /* where the current block's code byte goes */
    size_t out = 1;
    uint8_t code = 1;   /* 1 + number of data bytes in the current block */
    size_t i;
    for (i = 0; i < len; i++) {
        if (src[i] == 0u) {
            dst[code_at] = code;
            code_at = out++;
            code = 1;
        } else {
            dst[out++] = src[i];
            code++;
            if (code == 0xFFu) { /* full block of 254 data bytes, no implied zero */
                dst[code_at] = code;
                code = 1;
                if (i + 1u == len) {
                    return out; /* canonical: no empty block after a final full one */
                }
                code_at = out++;
            }
        }
    }
    dst[code_at] = code;
    return out;
}

int exo_cobs_decode(const uint8_t *src, size_t len, uint8_t *dst, size_t cap)
{
    size_t i = 0;
    size_t out = 0;
    while (i < len) {
        uint8_t code = src[i++];
        uint8_t k;
        if (code == 0u) {
            return -1;
        }
        if (i + (size_t)code - 1u > len) {
            return -1; /* the block runs past the end of the frame */
        }
        for (k = 1; k < code; k++) {
            if (src[i] == 0u || out >= cap) {
                return -1;
            }
            dst[out++] = src[i++];
        }
        if (code != 0xFFu && i < len) {
            if (out >= cap) {
                return -1;
            }
            dst[out++] = 0u;
        }
    }
    return (int)out;
}

static const exo_msg_desc_t msg_table[] = {
    {EXO_MSG_HEARTBEAT, "HEARTBEAT", ""},
    {EXO_MSG_TORQUE_CMD, "TORQUE_CMD", "hhh"},
    {EXO_MSG_GLOVE_CMD, "GLOVE_CMD", "B"},
    {EXO_MSG_ENABLE, "ENABLE", ""},
    {EXO_MSG_DISABLE, "DISABLE", ""},
    {EXO_MSG_ESTOP, "ESTOP", ""},
    {EXO_MSG_ESTOP_RESET, "ESTOP_RESET", "I"},
    {EXO_MSG_PARAM_SET, "PARAM_SET", "BBi"},
    {EXO_MSG_VERSION_REQUEST, "VERSION_REQUEST", ""},
    {EXO_MSG_JOINT_STATE, "JOINT_STATE", "IiiiiiihhhHBH"},
    {EXO_MSG_GLOVE_STATE, "GLOVE_STATE", "BBI"},
    {EXO_MSG_FAULT, "FAULT", "HHB"},
    {EXO_MSG_FIRMWARE_VERSION, "FIRMWARE_VERSION", "BBBBII"},
    {EXO_MSG_ACK, "ACK", "HBBi"},
    {EXO_MSG_LINK_STATS, "LINK_STATS", "IIIIIII"},
};
#define MSG_TABLE_LEN (sizeof(msg_table) / sizeof(msg_table[0]))

const exo_msg_desc_t *exo_msg_desc(uint8_t type)
{
    size_t i;
    for (i = 0; i < MSG_TABLE_LEN; i++) {
        if (msg_table[i].type == type) {
            return &msg_table[i];
        }
    }
    return NULL;
}

const exo_msg_desc_t *exo_msg_desc_by_name(const char *name)
{
    size_t i;
    for (i = 0; i < MSG_TABLE_LEN; i++) {
        if (strcmp(msg_table[i].name, name) == 0) {
            return &msg_table[i];
        }
    }
    return NULL;
}

static int code_size(char c)
{
    switch (c) {
    case 'B':
    case 'b':
        return 1;
    case 'H':
    case 'h':
        return 2;
    case 'I':
    case 'i':
        return 4;
    default:
        return -1;
    }
}

int exo_layout_size(const char *layout)
{
    int total = 0;
    for (; *layout != '\0'; layout++) {
        int s = code_size(*layout);
        if (s < 0) {
            return -1;
        }
        total += s;
    }
    return total;
}

unsigned exo_layout_count(const char *layout)
{
    return (unsigned)strlen(layout);
}

void exo_put_u16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)(v >> 8);
}

void exo_put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)((v >> 8) & 0xFFu);
    p[2] = (uint8_t)((v >> 16) & 0xFFu);
    p[3] = (uint8_t)(v >> 24);
}

uint16_t exo_get_u16(const uint8_t *p)
{
    return (uint16_t)((uint16_t)p[0] | (uint16_t)((uint16_t)p[1] << 8));
}

uint32_t exo_get_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

int exo_pack_fields(uint8_t type, const int64_t *fields, unsigned nfields, uint8_t *payload)
{
    const exo_msg_desc_t *d = exo_msg_desc(type);
    const char *c;
    unsigned f = 0;
    int off = 0;
    if (d == NULL || nfields != exo_layout_count(d->layout)) {
        return -1;
    }
    for (c = d->layout; *c != '\0'; c++, f++) {
        int64_t v = fields[f];
        switch (*c) {
        case 'B':
            if (v < 0 || v > 0xFF) return -1;
            payload[off] = (uint8_t)v;
            off += 1;
            break;
        case 'b':
            if (v < -128 || v > 127) return -1;
            payload[off] = (uint8_t)(int8_t)v;
            off += 1;
            break;
        case 'H':
            if (v < 0 || v > 0xFFFF) return -1;
            exo_put_u16(&payload[off], (uint16_t)v);
            off += 2;
            break;
        case 'h':
            if (v < -32768 || v > 32767) return -1;
            exo_put_u16(&payload[off], (uint16_t)(int16_t)v);
            off += 2;
            break;
        case 'I':
            if (v < 0 || v > (int64_t)0xFFFFFFFFu) return -1;
            exo_put_u32(&payload[off], (uint32_t)v);
            off += 4;
            break;
        case 'i':
            if (v < -(int64_t)2147483648LL || v > 2147483647LL) return -1;
            exo_put_u32(&payload[off], (uint32_t)(int32_t)v);
            off += 4;
            break;
        default:
            return -1;
        }
    }
    return off;
}

int exo_unpack_fields(uint8_t type, const uint8_t *payload, unsigned len, int64_t *fields)
{
    const exo_msg_desc_t *d = exo_msg_desc(type);
    const char *c;
    unsigned f = 0;
    unsigned off = 0;
    if (d == NULL || (int)len != exo_layout_size(d->layout)) {
        return -1;
    }
    for (c = d->layout; *c != '\0'; c++, f++) {
        switch (*c) {
        case 'B':
            fields[f] = payload[off];
            off += 1;
            break;
        case 'b':
            fields[f] = (int8_t)payload[off];
            off += 1;
            break;
        case 'H':
            fields[f] = exo_get_u16(&payload[off]);
            off += 2;
            break;
        case 'h':
            fields[f] = (int16_t)exo_get_u16(&payload[off]);
            off += 2;
            break;
        case 'I':
            fields[f] = exo_get_u32(&payload[off]);
            off += 4;
            break;
        default: /* 'i' (layouts are fixed strings in msg_table) */
            fields[f] = (int32_t)exo_get_u32(&payload[off]);
            off += 4;
            break;
        }
    }
    return (int)f;
}

size_t exo_encode_frame(uint8_t type, uint16_t seq, const uint8_t *payload, uint8_t len, uint8_t *out)
{
    uint8_t raw[EXO_MAX_FRAME];
    size_t n;
    size_t enc;
    if (len > EXO_MAX_PAYLOAD) {
        return 0;
    }
    raw[0] = (uint8_t)EXO_PROTOCOL_VERSION;
    raw[1] = type;
    exo_put_u16(&raw[2], seq);
    raw[4] = len;
    if (len > 0u) {
        memcpy(&raw[EXO_HEADER_LEN], payload, len);
    }
    n = EXO_HEADER_LEN + len;
    exo_put_u32(&raw[n], exo_crc32(raw, n));
    n += EXO_CRC_LEN;
    out[0] = 0u;
    enc = exo_cobs_encode(raw, n, &out[1]);
    out[1 + enc] = 0u;
    return enc + 2u;
}

size_t exo_encode_fields(uint8_t type, uint16_t seq, const int64_t *fields, unsigned nfields, uint8_t *out)
{
    uint8_t payload[EXO_MAX_PAYLOAD];
    int len = exo_pack_fields(type, fields, nfields, payload);
    if (len < 0) {
        return 0;
    }
    return exo_encode_frame(type, seq, payload, (uint8_t)len, out);
}

void exo_decoder_init(exo_decoder_t *dec, exo_accept_t accept)
{
    memset(dec, 0, sizeof(*dec));
    dec->accept = accept;
}

static int type_accepted(const exo_decoder_t *dec, uint8_t type)
{
    if (exo_msg_desc(type) == NULL) {
        return 0;
    }
    if (dec->accept == EXO_ACCEPT_HOST_TO_DEVICE) {
        return type < 0x80u;
    }
    if (dec->accept == EXO_ACCEPT_DEVICE_TO_HOST) {
        return type >= 0x80u;
    }
    return 1;
}

/* Check one complete (still stuffed) frame of dec->n bytes. Checks in the order of the
 * spec: COBS -> minimum length -> CRC -> version -> length byte -> type -> payload size. */
static exo_rx_result_t check_frame(exo_decoder_t *dec, exo_frame_t *out)
{
    int n = exo_cobs_decode(dec->buf, dec->n, dec->buf, sizeof(dec->buf));
    const exo_msg_desc_t *d;
    uint8_t len;
    if (n < 0) {
        return EXO_RX_ERR_FRAMING;
    }
    if ((unsigned)n < EXO_MIN_FRAME) {
        return EXO_RX_ERR_LENGTH;
    }
    if (exo_crc32(dec->buf, (size_t)n - EXO_CRC_LEN) != exo_get_u32(&dec->buf[n - (int)EXO_CRC_LEN])) {
        return EXO_RX_ERR_CRC;
    }
    if (dec->buf[0] != EXO_PROTOCOL_VERSION) {
        return EXO_RX_ERR_VERSION;
    }
    len = dec->buf[4];
    if (len > EXO_MAX_PAYLOAD || (unsigned)n != EXO_MIN_FRAME + len) {
        return EXO_RX_ERR_LENGTH;
    }
    if (!type_accepted(dec, dec->buf[1])) {
        return EXO_RX_ERR_UNKNOWN_TYPE;
    }
    d = exo_msg_desc(dec->buf[1]);
    if ((int)len != exo_layout_size(d->layout)) {
        return EXO_RX_ERR_LENGTH;
    }
    out->version = dec->buf[0];
    out->type = dec->buf[1];
    out->seq = exo_get_u16(&dec->buf[2]);
    out->len = len;
    if (len > 0u) {
        memcpy(out->payload, &dec->buf[EXO_HEADER_LEN], len);
    }
    return EXO_RX_FRAME;
}

exo_rx_result_t exo_decoder_push(exo_decoder_t *dec, uint8_t byte, exo_frame_t *out)
{
    exo_rx_result_t r;
    if (byte != 0u) {
        if (dec->n < sizeof(dec->buf)) {
            dec->buf[dec->n++] = byte;
        } else {
            dec->overflow = 1u;
        }
        return EXO_RX_NONE;
    }
    /* delimiter: judge what has accumulated since the previous one */
    if (dec->overflow) {
        r = EXO_RX_ERR_LENGTH;
    } else if (dec->n == 0u) {
        return EXO_RX_NONE; /* empty frame between two delimiters: not an error */
    } else {
        r = check_frame(dec, out);
    }
    dec->n = 0;
    dec->overflow = 0;
    switch (r) {
    case EXO_RX_FRAME:
        dec->stats.frames_ok++;
        break;
    case EXO_RX_ERR_CRC:
        dec->stats.err_crc++;
        break;
    case EXO_RX_ERR_FRAMING:
        dec->stats.err_framing++;
        break;
    case EXO_RX_ERR_LENGTH:
        dec->stats.err_length++;
        break;
    case EXO_RX_ERR_VERSION:
        dec->stats.err_version++;
        break;
    default:
        dec->stats.err_unknown_type++;
        break;
    }
    return r;
}
