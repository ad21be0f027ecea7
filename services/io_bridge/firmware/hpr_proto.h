/*
 * hpr_proto.h — laptop <-> Arduino Mega link codec (C twin of services/io_bridge/protocol.py).
 *
 * Wire: COBS(TYPE | SEQ | PAYLOAD | CRC16-LE) followed by one 0x00 delimiter.
 * CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) over TYPE, SEQ and PAYLOAD.
 * Multi-byte fields are little-endian. Tables: ../PROTOCOL.md.
 * Plain C99, no allocation, no Arduino dependency: compiled for the AVR by the sketch and for the
 * host by the tests (tests/test_io_bridge_firmware.py) against the same golden vectors.
 */
#ifndef HPR_PROTO_H
#define HPR_PROTO_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define HPR_PROTOCOL_VERSION 1
#define HPR_N_ADC 12
#define HPR_MAX_FRAME 64                       /* longest decoded frame (SENSORS: 46 bytes) */
#define HPR_MAX_ENCODED (HPR_MAX_FRAME + 2)    /* COBS adds 1 byte per 254, plus the leading code */
#define HPR_MAX_WIRE (HPR_MAX_ENCODED + 1)     /* plus the 0x00 delimiter */

/* Device -> host */
#define HPR_T_HELLO 0x01
#define HPR_T_SENSORS 0x02
#define HPR_T_HEARTBEAT_ACK 0x03
/* Host -> device */
#define HPR_T_HELLO_REQ 0x81
#define HPR_T_MOTOR 0x82
#define HPR_T_RELAYS 0x83
#define HPR_T_HEARTBEAT 0x84

/* Payload sizes */
#define HPR_LEN_HELLO 10
#define HPR_LEN_SENSORS 42
#define HPR_LEN_HEARTBEAT_ACK 6
#define HPR_LEN_HELLO_REQ 6
#define HPR_LEN_MOTOR 5
#define HPR_LEN_RELAYS 1
#define HPR_LEN_HEARTBEAT 2

/* Fault flags */
#define HPR_F_WATCHDOG 0x0001
#define HPR_F_OVERCURRENT_L 0x0002
#define HPR_F_OVERCURRENT_R 0x0004
#define HPR_F_RX_ERROR 0x0008
#define HPR_F_LOOP_OVERRUN 0x0010
#define HPR_F_BOOT 0x0020
#define HPR_F_RELAY_REFUSED 0x0040   /* a RELAYS command opening every source without the e-stop bit */

/* RELAYS byte: bits 0-3 S1..S4, bit 7 explicit emergency stop (the only way to open every source). */
#define HPR_RELAY_MASK 0x0F
#define HPR_RELAY_ESTOP 0x80
/* Make-before-break: new contacts are held closed this long before old ones open (5 sensor periods). */
#define HPR_RELAY_SETTLE_MS 50

#define HPR_DUTY_FULL 10000
#define HPR_DIR_LEFT_REVERSE 0x01
#define HPR_DIR_RIGHT_REVERSE 0x02

/* Decode errors (negative return values) */
#define HPR_E_COBS (-1)
#define HPR_E_SHORT (-2)
#define HPR_E_CRC (-3)
#define HPR_E_TYPE (-4)
#define HPR_E_LENGTH (-5)
#define HPR_E_SPACE (-6)

typedef struct {
    uint8_t protocol, fw_major, fw_minor, fw_patch, n_adc;
    uint16_t watchdog_ms, link_timeout_ms;
    uint8_t sensor_period_ms;
} hpr_hello_t;

typedef struct {
    uint32_t t_ms;
    int32_t enc_left, enc_right;
    uint16_t adc[HPR_N_ADC];
    uint8_t relays;
    uint16_t faults;
    uint8_t cmd_seq;
    uint16_t rx_bad;
} hpr_sensors_t;

typedef struct { uint16_t nonce; uint32_t t_ms; } hpr_heartbeat_ack_t;
typedef struct { uint8_t protocol; uint16_t watchdog_ms, link_timeout_ms; uint8_t sensor_period_ms; } hpr_hello_req_t;
typedef struct { uint16_t duty_left, duty_right; uint8_t direction; } hpr_motor_t;

uint16_t hpr_crc16(const uint8_t *data, size_t len);
size_t hpr_cobs_encode(const uint8_t *in, size_t len, uint8_t *out);
int hpr_cobs_decode(const uint8_t *in, size_t len, uint8_t *out, size_t cap);
int hpr_payload_size(uint8_t type);

/* COBS-encode TYPE|SEQ|PAYLOAD|CRC into out (>= HPR_MAX_WIRE bytes), append 0x00; returns the length. */
size_t hpr_frame_encode(uint8_t type, uint8_t seq, const uint8_t *payload, size_t plen, uint8_t *out);
/* Decode one COBS frame (without delimiter); returns the payload length or an HPR_E_* error. */
int hpr_frame_decode(const uint8_t *enc, size_t len, uint8_t *type, uint8_t *seq, uint8_t *payload, size_t cap);

size_t hpr_pack_hello(const hpr_hello_t *m, uint8_t *out);
size_t hpr_pack_sensors(const hpr_sensors_t *m, uint8_t *out);
size_t hpr_pack_heartbeat_ack(const hpr_heartbeat_ack_t *m, uint8_t *out);
size_t hpr_pack_hello_req(const hpr_hello_req_t *m, uint8_t *out);
size_t hpr_pack_motor(const hpr_motor_t *m, uint8_t *out);
void hpr_unpack_hello(const uint8_t *p, hpr_hello_t *m);
void hpr_unpack_sensors(const uint8_t *p, hpr_sensors_t *m);
void hpr_unpack_hello_req(const uint8_t *p, hpr_hello_req_t *m);
void hpr_unpack_motor(const uint8_t *p, hpr_motor_t *m);

/* Streaming receiver: push bytes one at a time; when a delimiter completes a frame, returns its
 * encoded length n > 0 and buf[0..n) holds it (delimiter stripped) until the next push; returns 0
 * otherwise. Frames longer than HPR_MAX_ENCODED are dropped and counted in oversize. */
typedef struct {
    uint8_t buf[HPR_MAX_ENCODED];
    uint8_t len;
    uint8_t overflow;
    uint16_t oversize;
} hpr_rx_t;

/* Relay interlock (twin of protocol.relay_next): the outputs to drive now for `request` given the
 * closed `current`. E-stop bit: the request at once. No source requested: *refused = 1, current kept.
 * No currently closed source kept: current | request first (make), the request itself once the new
 * contacts have been closed for HPR_RELAY_SETTLE_MS (call again with the same request: break). */
uint8_t hpr_relay_next(uint8_t current, uint8_t request, uint8_t *refused);

void hpr_rx_init(hpr_rx_t *rx);
int hpr_rx_push(hpr_rx_t *rx, uint8_t byte);

#ifdef __cplusplus
}
#endif
#endif
