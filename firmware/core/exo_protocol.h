/*
 * exo_protocol.h - wire protocol of the exoskeleton's Arduino Due link (portable C99).
 *
 * Specification: src/exo_hw_bridge/doc/protocol.md (version 1). The Python twin is
 * src/exo_hw_bridge/exo_hw_bridge/protocol.py; both pass test_vectors/vectors.txt.
 *
 * Frame (before byte stuffing), all multi-byte fields little-endian:
 *   version u8 | type u8 | seq u16 | len u8 | payload[len] | crc32 u32
 * crc32 = CRC-32/ISO-HDLC over version..payload. The frame is COBS-encoded and sent
 * as 0x00 <cobs bytes> 0x00. Payload layouts are the strings in exo_msg_table():
 * B u8, b i8, H u16, h i16, I u32, i i32 (as in Python's struct module).
 */
#ifndef EXO_PROTOCOL_H
#define EXO_PROTOCOL_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define EXO_PROTOCOL_VERSION 1u
#define EXO_HEADER_LEN 5u
#define EXO_CRC_LEN 4u
#define EXO_MAX_PAYLOAD 64u
#define EXO_MIN_FRAME (EXO_HEADER_LEN + EXO_CRC_LEN)
#define EXO_MAX_FRAME (EXO_HEADER_LEN + EXO_MAX_PAYLOAD + EXO_CRC_LEN)
/* COBS adds one code byte per started block of 254 bytes: 1 for frames < 254 bytes. */
#define EXO_MAX_ENCODED (EXO_MAX_FRAME + 1u)
/* Bytes on the wire for the largest frame, both delimiters included. */
#define EXO_MAX_WIRE (EXO_MAX_ENCODED + 2u)
#define EXO_MAX_FIELDS 16u

/* Message types: 0x01..0x7F host -> device, 0x81..0xFF device -> host. */
enum {
    EXO_MSG_HEARTBEAT = 0x01,
    EXO_MSG_TORQUE_CMD = 0x02,
    EXO_MSG_GLOVE_CMD = 0x03,
    EXO_MSG_ENABLE = 0x04,
    EXO_MSG_DISABLE = 0x05,
    EXO_MSG_ESTOP = 0x06,
    EXO_MSG_ESTOP_RESET = 0x07,
    EXO_MSG_PARAM_SET = 0x08,
    EXO_MSG_VERSION_REQUEST = 0x09,
    EXO_MSG_JOINT_STATE = 0x81,
    EXO_MSG_GLOVE_STATE = 0x82,
    EXO_MSG_FAULT = 0x83,
    EXO_MSG_FIRMWARE_VERSION = 0x84,
    EXO_MSG_ACK = 0x85,
    EXO_MSG_LINK_STATS = 0x86
};

/* Result of pushing one byte into the decoder. */
typedef enum {
    EXO_RX_NONE = 0,      /* nothing complete yet (or an empty frame was skipped) */
    EXO_RX_FRAME = 1,     /* a valid frame is in *out */
    EXO_RX_ERR_CRC = 2,
    EXO_RX_ERR_FRAMING = 3,
    EXO_RX_ERR_LENGTH = 4,
    EXO_RX_ERR_VERSION = 5,
    EXO_RX_ERR_UNKNOWN_TYPE = 6
} exo_rx_result_t;

/* Which message types a decoder accepts; others count as unknown_type. */
typedef enum { EXO_ACCEPT_ANY = 0, EXO_ACCEPT_HOST_TO_DEVICE = 1, EXO_ACCEPT_DEVICE_TO_HOST = 2 } exo_accept_t;

typedef struct {
    uint8_t type;
    const char *name;   /* e.g. "TORQUE_CMD" */
    const char *layout; /* field codes, e.g. "hhh" */
} exo_msg_desc_t;

typedef struct {
    uint8_t version;
    uint8_t type;
    uint16_t seq;
    uint8_t len;
    uint8_t payload[EXO_MAX_PAYLOAD];
} exo_frame_t;

typedef struct {
    uint32_t frames_ok;
    uint32_t err_crc;
    uint32_t err_framing;
    uint32_t err_length;
    uint32_t err_version;
    uint32_t err_unknown_type;
} exo_rx_stats_t;

typedef struct {
    uint8_t buf[EXO_MAX_ENCODED];
    uint16_t n;
    uint8_t overflow; /* more than EXO_MAX_ENCODED bytes since the last delimiter */
    exo_accept_t accept;
    exo_rx_stats_t stats;
} exo_decoder_t;

/* CRC-32/ISO-HDLC: poly 0x04C11DB7 (reflected 0xEDB88320), init 0xFFFFFFFF,
 * refin = refout = true, xorout 0xFFFFFFFF; check("123456789") = 0xCBF43926. */
uint32_t exo_crc32(const uint8_t *data, size_t len);

/* COBS. encode: dst needs len + len/254 + 1 bytes; returns the encoded length.
 * decode: returns the decoded length, or -1 if src is not a valid COBS block or the
 * output would exceed cap. In-place decoding (dst == src) is allowed. */
size_t exo_cobs_encode(const uint8_t *src, size_t len, uint8_t *dst);
int exo_cobs_decode(const uint8_t *src, size_t len, uint8_t *dst, size_t cap);

/* Message table. Returns NULL for an unknown type / name. */
const exo_msg_desc_t *exo_msg_desc(uint8_t type);
const exo_msg_desc_t *exo_msg_desc_by_name(const char *name);
/* Payload length of a layout string, or -1 if it holds an unknown code. */
int exo_layout_size(const char *layout);
/* Number of fields of a layout string. */
unsigned exo_layout_count(const char *layout);

/* Pack / unpack payload fields of a message type (fields as int64 values, layout order).
 * pack returns the payload length, or -1 for an unknown type, a wrong field count or a
 * value out of its field's range. unpack returns the field count or -1 (unknown type,
 * wrong payload length). */
int exo_pack_fields(uint8_t type, const int64_t *fields, unsigned nfields, uint8_t *payload);
int exo_unpack_fields(uint8_t type, const uint8_t *payload, unsigned len, int64_t *fields);

/* Encode a complete wire frame 0x00 COBS(frame) 0x00 into out (EXO_MAX_WIRE bytes).
 * Returns the number of bytes, or 0 if len > EXO_MAX_PAYLOAD. */
size_t exo_encode_frame(uint8_t type, uint16_t seq, const uint8_t *payload, uint8_t len, uint8_t *out);
/* Same, packing the fields first; 0 on a packing error. */
size_t exo_encode_fields(uint8_t type, uint16_t seq, const int64_t *fields, unsigned nfields, uint8_t *out);

void exo_decoder_init(exo_decoder_t *dec, exo_accept_t accept);
/* Push one received byte. Never fails; every malformed frame is counted in dec->stats
 * and reported by its result code; a valid frame is copied to *out. */
exo_rx_result_t exo_decoder_push(exo_decoder_t *dec, uint8_t byte, exo_frame_t *out);

/* Little-endian helpers. */
void exo_put_u16(uint8_t *p, uint16_t v);
void exo_put_u32(uint8_t *p, uint32_t v);
uint16_t exo_get_u16(const uint8_t *p);
uint32_t exo_get_u32(const uint8_t *p);

#ifdef __cplusplus
}
#endif
#endif /* EXO_PROTOCOL_H */
