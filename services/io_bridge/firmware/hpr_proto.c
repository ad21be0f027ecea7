/* hpr_proto.c — see hpr_proto.h. Byte-for-byte the same as services/io_bridge/protocol.py. */
#include "hpr_proto.h"

#include <string.h>

uint16_t hpr_crc16(const uint8_t *data, size_t len) {
    /* CRC-16/CCITT-FALSE, bitwise (no 512-byte table in the Mega's 8 KiB of RAM). */
    uint16_t crc = 0xFFFF;
    size_t i;
    uint8_t b;
    for (i = 0; i < len; i++) {
        crc ^= (uint16_t)data[i] << 8;
        for (b = 0; b < 8; b++) crc = (crc & 0x8000) ? (uint16_t)((crc << 1) ^ 0x1021) : (uint16_t)(crc << 1);
    }
    return crc;
}

size_t hpr_cobs_encode(const uint8_t *in, size_t len, uint8_t *out) {
    /* Minimal COBS: a 254-byte run ending the data gets no empty trailing block. */
    size_t code_idx = 0, o = 1, i;
    uint8_t code = 1;
    int open_block = 1;
    for (i = 0; i < len; i++) {
        if (in[i]) {
            out[o++] = in[i];
            code++;
        }
        if (!in[i] || code == 0xFF) {
            out[code_idx] = code;
            code = 1;
            if (!in[i] || i + 1 < len) {
                code_idx = o++;
            } else {
                open_block = 0;
            }
        }
    }
    if (open_block) out[code_idx] = code;
    return o;
}

int hpr_cobs_decode(const uint8_t *in, size_t len, uint8_t *out, size_t cap) {
    size_t i = 0, o = 0, end;
    uint8_t code;
    while (i < len) {
        code = in[i];
        if (code == 0) return HPR_E_COBS;
        end = i + code;
        if (end > len) return HPR_E_COBS;
        for (i = i + 1; i < end; i++) {
            if (o >= cap) return HPR_E_SPACE;
            out[o++] = in[i];
        }
        if (code != 0xFF && i < len) {
            if (o >= cap) return HPR_E_SPACE;
            out[o++] = 0;
        }
    }
    return (int)o;
}

int hpr_payload_size(uint8_t type) {
    switch (type) {
    case HPR_T_HELLO: return HPR_LEN_HELLO;
    case HPR_T_SENSORS: return HPR_LEN_SENSORS;
    case HPR_T_HEARTBEAT_ACK: return HPR_LEN_HEARTBEAT_ACK;
    case HPR_T_HELLO_REQ: return HPR_LEN_HELLO_REQ;
    case HPR_T_MOTOR: return HPR_LEN_MOTOR;
    case HPR_T_RELAYS: return HPR_LEN_RELAYS;
    case HPR_T_HEARTBEAT: return HPR_LEN_HEARTBEAT;
    default: return -1;
    }
}

size_t hpr_frame_encode(uint8_t type, uint8_t seq, const uint8_t *payload, size_t plen, uint8_t *out) {
    uint8_t raw[HPR_MAX_FRAME];
    uint16_t crc;
    size_t n;
    if (plen + 4 > HPR_MAX_FRAME) return 0;
    raw[0] = type;
    raw[1] = seq;
    memcpy(raw + 2, payload, plen);
    crc = hpr_crc16(raw, plen + 2);
    raw[plen + 2] = (uint8_t)(crc & 0xFF);
    raw[plen + 3] = (uint8_t)(crc >> 8);
    n = hpr_cobs_encode(raw, plen + 4, out);
    out[n++] = 0;
    return n;
}

int hpr_frame_decode(const uint8_t *enc, size_t len, uint8_t *type, uint8_t *seq, uint8_t *payload, size_t cap) {
    uint8_t raw[HPR_MAX_FRAME];
    int n = hpr_cobs_decode(enc, len, raw, sizeof raw);
    int want;
    uint16_t crc;
    if (n < 0) return n == HPR_E_SPACE ? HPR_E_LENGTH : n;
    if (n < 4) return HPR_E_SHORT;
    crc = (uint16_t)raw[n - 2] | ((uint16_t)raw[n - 1] << 8);
    if (hpr_crc16(raw, (size_t)n - 2) != crc) return HPR_E_CRC;
    want = hpr_payload_size(raw[0]);
    if (want < 0) return HPR_E_TYPE;
    if (n - 4 != want) return HPR_E_LENGTH;
    if ((size_t)want > cap) return HPR_E_SPACE;
    *type = raw[0];
    *seq = raw[1];
    memcpy(payload, raw + 2, (size_t)want);
    return want;
}

static uint8_t *put16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); return p + 2; }
static uint8_t *put32(uint8_t *p, uint32_t v) {
    p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); p[2] = (uint8_t)(v >> 16); p[3] = (uint8_t)(v >> 24);
    return p + 4;
}
static uint16_t get16(const uint8_t *p) { return (uint16_t)p[0] | ((uint16_t)p[1] << 8); }
static uint32_t get32(const uint8_t *p) {
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

size_t hpr_pack_hello(const hpr_hello_t *m, uint8_t *out) {
    uint8_t *p = out;
    *p++ = m->protocol; *p++ = m->fw_major; *p++ = m->fw_minor; *p++ = m->fw_patch; *p++ = m->n_adc;
    p = put16(p, m->watchdog_ms);
    p = put16(p, m->link_timeout_ms);
    *p++ = m->sensor_period_ms;
    return (size_t)(p - out);
}

size_t hpr_pack_sensors(const hpr_sensors_t *m, uint8_t *out) {
    uint8_t *p = out;
    uint8_t i;
    p = put32(p, m->t_ms);
    p = put32(p, (uint32_t)m->enc_left);
    p = put32(p, (uint32_t)m->enc_right);
    for (i = 0; i < HPR_N_ADC; i++) p = put16(p, m->adc[i]);
    *p++ = m->relays;
    p = put16(p, m->faults);
    *p++ = m->cmd_seq;
    p = put16(p, m->rx_bad);
    return (size_t)(p - out);
}

size_t hpr_pack_heartbeat_ack(const hpr_heartbeat_ack_t *m, uint8_t *out) {
    put32(put16(out, m->nonce), m->t_ms);
    return HPR_LEN_HEARTBEAT_ACK;
}

size_t hpr_pack_hello_req(const hpr_hello_req_t *m, uint8_t *out) {
    uint8_t *p = out;
    *p++ = m->protocol;
    p = put16(p, m->watchdog_ms);
    p = put16(p, m->link_timeout_ms);
    *p++ = m->sensor_period_ms;
    return (size_t)(p - out);
}

size_t hpr_pack_motor(const hpr_motor_t *m, uint8_t *out) {
    uint8_t *p = put16(put16(out, m->duty_left), m->duty_right);
    *p++ = m->direction;
    return (size_t)(p - out);
}

void hpr_unpack_hello(const uint8_t *p, hpr_hello_t *m) {
    m->protocol = p[0]; m->fw_major = p[1]; m->fw_minor = p[2]; m->fw_patch = p[3]; m->n_adc = p[4];
    m->watchdog_ms = get16(p + 5);
    m->link_timeout_ms = get16(p + 7);
    m->sensor_period_ms = p[9];
}

void hpr_unpack_sensors(const uint8_t *p, hpr_sensors_t *m) {
    uint8_t i;
    m->t_ms = get32(p);
    m->enc_left = (int32_t)get32(p + 4);
    m->enc_right = (int32_t)get32(p + 8);
    for (i = 0; i < HPR_N_ADC; i++) m->adc[i] = get16(p + 12 + 2 * i);
    p += 12 + 2 * HPR_N_ADC;
    m->relays = p[0];
    m->faults = get16(p + 1);
    m->cmd_seq = p[3];
    m->rx_bad = get16(p + 4);
}

void hpr_unpack_hello_req(const uint8_t *p, hpr_hello_req_t *m) {
    m->protocol = p[0];
    m->watchdog_ms = get16(p + 1);
    m->link_timeout_ms = get16(p + 3);
    m->sensor_period_ms = p[5];
}

void hpr_unpack_motor(const uint8_t *p, hpr_motor_t *m) {
    m->duty_left = get16(p);
    m->duty_right = get16(p + 2);
    m->direction = p[4];
}

void hpr_rx_init(hpr_rx_t *rx) {
    rx->len = 0;
    rx->overflow = 0;
    rx->oversize = 0;
}

int hpr_rx_push(hpr_rx_t *rx, uint8_t byte) {
    int n;
    if (byte == 0) {
        if (rx->overflow) {
            rx->overflow = 0;
            rx->len = 0;
            if (rx->oversize < 0xFFFF) rx->oversize++;
            return 0;
        }
        n = rx->len;
        rx->len = 0;
        return n;   /* 0 for back-to-back delimiters: not a frame, not an error */
    }
    if (rx->overflow) return 0;
    if (rx->len >= HPR_MAX_ENCODED) {
        rx->overflow = 1;
        rx->len = 0;
        return 0;
    }
    rx->buf[rx->len++] = byte;
    return 0;
}

uint8_t hpr_relay_next(uint8_t current, uint8_t request, uint8_t *refused) {
    uint8_t want = request & HPR_RELAY_MASK;
    current &= HPR_RELAY_MASK;
    *refused = 0;
    if (request & HPR_RELAY_ESTOP) return want;
    if (want == 0) {
        *refused = 1;
        return current;
    }
    if (current == 0 || (current & want)) return want;
    return (uint8_t)(current | want);
}
