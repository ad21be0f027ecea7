/*
 * Host build of the firmware codec (services/io_bridge/firmware/hpr_proto.c) for
 * tests/test_io_bridge_firmware.py. One command per stdin line, one answer line each:
 *   C <hex>                  -> CRC-16 as 4 hex digits
 *   K <hex>                  -> COBS encoding (no delimiter), hex
 *   X <hex>                  -> COBS decoding, hex, or "ERR <code>"
 *   E <type> <seq> <hex>     -> wire frame (COBS + 0x00), hex
 *   D <hex>                  -> "<type> <seq> <payload hex>" or "ERR <code>"
 *   S <hex>                  -> stream through hpr_rx_push: "<frames ok> <frames bad> <oversize>"
 *   PS t l r a0..a11 relays faults cmd rxbad | PH proto maj min pat nadc wd lt period
 *   PA nonce t | PQ proto wd lt period | PM dl dr dir         -> payload hex
 *   US <hex> | UH <hex> | UQ <hex> | UM <hex>                  -> decimal fields
 *   RN <current> <request>   -> "<outputs now> <refused>" (relay interlock, decimal)
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "hpr_proto.h"

static size_t unhex(const char *s, uint8_t *out, size_t cap) {
    size_t n = 0;
    while (s[0] && s[1] && n < cap) {
        unsigned v;
        if (sscanf(s, "%2x", &v) != 1) break;
        out[n++] = (uint8_t)v;
        s += 2;
    }
    return n;
}

static void hex(const uint8_t *b, size_t n) {
    for (size_t i = 0; i < n; i++) printf("%02x", b[i]);
}

int main(void) {
    static char line[8192];
    static uint8_t in[4096], out[4096];
    while (fgets(line, sizeof line, stdin)) {
        char cmd[4] = {0};
        char arg[8000] = {0};
        line[strcspn(line, "\n")] = 0;
        sscanf(line, "%3s %7999[^\n]", cmd, arg);
        if (!strcmp(cmd, "C")) {
            size_t n = unhex(arg, in, sizeof in);
            printf("%04x", hpr_crc16(in, n));
        } else if (!strcmp(cmd, "K")) {
            size_t n = unhex(arg, in, sizeof in);
            hex(out, hpr_cobs_encode(in, n, out));
        } else if (!strcmp(cmd, "X")) {
            size_t n = unhex(arg, in, sizeof in);
            int r = hpr_cobs_decode(in, n, out, sizeof out);
            if (r < 0) printf("ERR %d", r); else hex(out, (size_t)r);
        } else if (!strcmp(cmd, "E")) {
            unsigned t, s;
            char h[4000] = {0};
            sscanf(arg, "%u %u %3999s", &t, &s, h);
            size_t n = unhex(h, in, sizeof in);
            hex(out, hpr_frame_encode((uint8_t)t, (uint8_t)s, in, n, out));
        } else if (!strcmp(cmd, "D")) {
            uint8_t t, s;
            size_t n = unhex(arg, in, sizeof in);
            int r = hpr_frame_decode(in, n, &t, &s, out, sizeof out);
            if (r < 0) printf("ERR %d", r); else { printf("%u %u ", t, s); hex(out, (size_t)r); }
        } else if (!strcmp(cmd, "S")) {
            hpr_rx_t rx;
            uint8_t t, s, p[HPR_MAX_FRAME];
            unsigned ok = 0, bad = 0;
            size_t n = unhex(arg, in, sizeof in);
            hpr_rx_init(&rx);
            for (size_t i = 0; i < n; i++) {
                int k = hpr_rx_push(&rx, in[i]);
                if (k > 0) {
                    if (hpr_frame_decode(rx.buf, (size_t)k, &t, &s, p, sizeof p) >= 0) ok++; else bad++;
                }
            }
            printf("%u %u %u", ok, bad, rx.oversize);
        } else if (!strcmp(cmd, "PS")) {
            hpr_sensors_t m;
            long v[21];
            char *q = arg;
            for (int i = 0; i < 21; i++) v[i] = strtol(q, &q, 10);
            m.t_ms = (uint32_t)strtoul(arg, NULL, 10);
            m.enc_left = (int32_t)v[1];
            m.enc_right = (int32_t)v[2];
            for (int i = 0; i < HPR_N_ADC; i++) m.adc[i] = (uint16_t)v[3 + i];
            m.relays = (uint8_t)v[15]; m.faults = (uint16_t)v[16]; m.cmd_seq = (uint8_t)v[17]; m.rx_bad = (uint16_t)v[18];
            hex(out, hpr_pack_sensors(&m, out));
        } else if (!strcmp(cmd, "PH")) {
            hpr_hello_t m;
            unsigned a[8];
            sscanf(arg, "%u %u %u %u %u %u %u %u", &a[0], &a[1], &a[2], &a[3], &a[4], &a[5], &a[6], &a[7]);
            m.protocol = (uint8_t)a[0]; m.fw_major = (uint8_t)a[1]; m.fw_minor = (uint8_t)a[2]; m.fw_patch = (uint8_t)a[3];
            m.n_adc = (uint8_t)a[4]; m.watchdog_ms = (uint16_t)a[5]; m.link_timeout_ms = (uint16_t)a[6];
            m.sensor_period_ms = (uint8_t)a[7];
            hex(out, hpr_pack_hello(&m, out));
        } else if (!strcmp(cmd, "PA")) {
            hpr_heartbeat_ack_t m;
            unsigned long a, b;
            sscanf(arg, "%lu %lu", &a, &b);
            m.nonce = (uint16_t)a; m.t_ms = (uint32_t)b;
            hex(out, hpr_pack_heartbeat_ack(&m, out));
        } else if (!strcmp(cmd, "PQ")) {
            hpr_hello_req_t m;
            unsigned a[4];
            sscanf(arg, "%u %u %u %u", &a[0], &a[1], &a[2], &a[3]);
            m.protocol = (uint8_t)a[0]; m.watchdog_ms = (uint16_t)a[1]; m.link_timeout_ms = (uint16_t)a[2];
            m.sensor_period_ms = (uint8_t)a[3];
            hex(out, hpr_pack_hello_req(&m, out));
        } else if (!strcmp(cmd, "PM")) {
            hpr_motor_t m;
            unsigned a[3];
            sscanf(arg, "%u %u %u", &a[0], &a[1], &a[2]);
            m.duty_left = (uint16_t)a[0]; m.duty_right = (uint16_t)a[1]; m.direction = (uint8_t)a[2];
            hex(out, hpr_pack_motor(&m, out));
        } else if (!strcmp(cmd, "US")) {
            hpr_sensors_t m;
            unhex(arg, in, sizeof in);
            hpr_unpack_sensors(in, &m);
            printf("%lu %ld %ld", (unsigned long)m.t_ms, (long)m.enc_left, (long)m.enc_right);
            for (int i = 0; i < HPR_N_ADC; i++) printf(" %u", m.adc[i]);
            printf(" %u %u %u %u", m.relays, m.faults, m.cmd_seq, m.rx_bad);
        } else if (!strcmp(cmd, "UH")) {
            hpr_hello_t m;
            unhex(arg, in, sizeof in);
            hpr_unpack_hello(in, &m);
            printf("%u %u %u %u %u %u %u %u", m.protocol, m.fw_major, m.fw_minor, m.fw_patch, m.n_adc, m.watchdog_ms,
                   m.link_timeout_ms, m.sensor_period_ms);
        } else if (!strcmp(cmd, "UQ")) {
            hpr_hello_req_t m;
            unhex(arg, in, sizeof in);
            hpr_unpack_hello_req(in, &m);
            printf("%u %u %u %u", m.protocol, m.watchdog_ms, m.link_timeout_ms, m.sensor_period_ms);
        } else if (!strcmp(cmd, "RN")) {
            unsigned c, r;
            uint8_t refused;
            sscanf(arg, "%u %u", &c, &r);
            uint8_t next = hpr_relay_next((uint8_t)c, (uint8_t)r, &refused);
            printf("%u %u", next, refused);
        } else if (!strcmp(cmd, "UM")) {
            hpr_motor_t m;
            unhex(arg, in, sizeof in);
            hpr_unpack_motor(in, &m);
            printf("%u %u %u", m.duty_left, m.duty_right, m.direction);
        } else {
            printf("?");
        }
        printf("\n");
        fflush(stdout);
    }
    return 0;
}
