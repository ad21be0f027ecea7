/*
 * hpr io firmware for the Arduino Mega 2560: sensors, encoders, relays and H-bridges behind the
 * framed protocol of ../PROTOCOL.md (codec in hpr_proto.c, shared with the host tests).
 *
 * Loop: receive host frames (HELLO_REQ starts a session; MOTOR, RELAYS, HEARTBEAT), every sensor
 * period sample 12 ADC channels + both encoder counters and send one SENSORS frame, enforce the
 * motor watchdog (no MOTOR within watchdog_ms => both motors to zero) and the link timeout (host
 * silent => stop streaming, motors to zero; relays keep their state).
 */
#include "hpr_config.h"
#include "hpr_proto.h"

static volatile int32_t enc_left = 0, enc_right = 0;
static volatile uint8_t enc_left_state = 0, enc_right_state = 0;
/* x4 quadrature decoding: index = previous AB << 2 | current AB. */
static const int8_t QDEC[16] = {0, -1, 1, 0, 1, 0, 0, -1, -1, 0, 0, 1, 0, 1, -1, 0};

static hpr_rx_t rx;
static uint8_t tx_seq = 0, cmd_seq = 0, relays = HPR_DEFAULT_RELAYS;
static uint8_t relay_target = HPR_DEFAULT_RELAYS;   /* make-before-break: the pattern being switched to */
static uint32_t relay_made_ms = 0;
static bool streaming = false, motors_on = false;
static uint16_t watchdog_ms = HPR_WATCHDOG_MS, link_timeout_ms = HPR_LINK_TIMEOUT_MS;
static uint8_t period_ms = HPR_SENSOR_PERIOD_MS;
static uint16_t faults = HPR_F_BOOT, rx_bad = 0;
static uint32_t last_rx_ms = 0, last_motor_ms = 0, next_sensor_ms = 0;
static hpr_motor_t motor = {0, 0, 0};

static const uint8_t RELAY_PINS[4] = {HPR_PIN_RELAY_S1, HPR_PIN_RELAY_S2, HPR_PIN_RELAY_S3, HPR_PIN_RELAY_S4};

static void isr_left() {
    enc_left_state = (uint8_t)(((enc_left_state << 2) | HPR_ENC_LEFT_STATE()) & 0x0F);
    enc_left += QDEC[enc_left_state];
}

static void isr_right() {
    enc_right_state = (uint8_t)(((enc_right_state << 2) | HPR_ENC_RIGHT_STATE()) & 0x0F);
    enc_right += QDEC[enc_right_state];
}

static uint8_t duty8(uint16_t duty) {
    if (duty > HPR_DUTY_FULL) duty = HPR_DUTY_FULL;
    return (uint8_t)(((uint32_t)duty * 255UL + HPR_DUTY_FULL / 2) / HPR_DUTY_FULL);
}

static void drive(uint8_t pin_a, uint8_t pin_b, uint8_t pin_en, uint16_t duty, bool reverse) {
    uint8_t d = duty8(duty);
    analogWrite(reverse ? pin_a : pin_b, 0);   /* the idle input low first: never both high */
    analogWrite(reverse ? pin_b : pin_a, d);
    digitalWrite(pin_en, d ? HIGH : LOW);
}

static void apply_motor() {
    drive(HPR_PIN_LEFT_PWM_A, HPR_PIN_LEFT_PWM_B, HPR_PIN_LEFT_EN, motor.duty_left,
          motor.direction & HPR_DIR_LEFT_REVERSE);
    drive(HPR_PIN_RIGHT_PWM_A, HPR_PIN_RIGHT_PWM_B, HPR_PIN_RIGHT_EN, motor.duty_right,
          motor.direction & HPR_DIR_RIGHT_REVERSE);
    motors_on = motor.duty_left || motor.duty_right;
}

static void motors_off() {
    motor.duty_left = motor.duty_right = 0;
    apply_motor();
}

static void apply_relays() {
    for (uint8_t i = 0; i < 4; i++) digitalWrite(RELAY_PINS[i], (relays >> i) & 1 ? HIGH : LOW);
}

static void send(uint8_t type, const uint8_t *payload, size_t len) {
    uint8_t wire[HPR_MAX_WIRE];
    size_t n = hpr_frame_encode(type, tx_seq++, payload, len, wire);
    Serial.write(wire, n);
}

static void handle(const uint8_t *enc, size_t len, uint32_t now) {
    uint8_t type, seq, p[HPR_MAX_FRAME];
    int n = hpr_frame_decode(enc, len, &type, &seq, p, sizeof p);
    if (n < 0 || !(type & 0x80)) {   /* corrupt, or a device->host type: not for us */
        if (rx_bad < 0xFFFF) rx_bad++;
        faults |= HPR_F_RX_ERROR;
        return;
    }
    if (type == HPR_T_HELLO_REQ) {
        hpr_hello_req_t req;
        hpr_hello_t hello;
        uint8_t out[HPR_LEN_HELLO];
        hpr_unpack_hello_req(p, &req);
        watchdog_ms = req.watchdog_ms < 20 ? 20 : req.watchdog_ms;
        link_timeout_ms = req.link_timeout_ms < 100 ? 100 : req.link_timeout_ms;
        period_ms = req.sensor_period_ms ? req.sensor_period_ms : 1;
        streaming = req.protocol == HPR_PROTOCOL_VERSION;
        faults = HPR_F_BOOT;
        last_rx_ms = last_motor_ms = now;
        next_sensor_ms = now;
        motors_off();
        hello.protocol = HPR_PROTOCOL_VERSION;
        hello.fw_major = HPR_FW_MAJOR;
        hello.fw_minor = HPR_FW_MINOR;
        hello.fw_patch = HPR_FW_PATCH;
        hello.n_adc = HPR_N_ADC;
        hello.watchdog_ms = watchdog_ms;
        hello.link_timeout_ms = link_timeout_ms;
        hello.sensor_period_ms = period_ms;
        send(HPR_T_HELLO, out, hpr_pack_hello(&hello, out));
        return;
    }
    if (!streaming) return;   /* no session: everything but HELLO_REQ is ignored */
    last_rx_ms = now;
    if (type == HPR_T_MOTOR) {
        hpr_unpack_motor(p, &motor);
        cmd_seq = seq;
        last_motor_ms = now;
        faults &= (uint16_t)~HPR_F_WATCHDOG;
        apply_motor();
    } else if (type == HPR_T_RELAYS) {
        uint8_t refused;
        uint8_t next = hpr_relay_next(relays, p[0], &refused);
        if (refused) {
            faults |= HPR_F_RELAY_REFUSED;   /* the bus is never left without a source */
        } else {
            relay_target = p[0] & HPR_RELAY_MASK;
            if (next != relays) {
                relays = next;
                relay_made_ms = now;
                apply_relays();
            }
        }
    } else if (type == HPR_T_HEARTBEAT) {
        hpr_heartbeat_ack_t ack;
        uint8_t out[HPR_LEN_HEARTBEAT_ACK];
        ack.nonce = (uint16_t)(p[0] | (p[1] << 8));
        ack.t_ms = now;
        send(HPR_T_HEARTBEAT_ACK, out, hpr_pack_heartbeat_ack(&ack, out));
    }
}

static void send_sensors(uint32_t now) {
    hpr_sensors_t s;
    uint8_t out[HPR_LEN_SENSORS];
    s.t_ms = now;
    noInterrupts();
    s.enc_left = enc_left;
    s.enc_right = enc_right;
    interrupts();
    for (uint8_t i = 0; i < HPR_N_ADC; i++) s.adc[i] = (uint16_t)analogRead(A0 + i);
    if (s.adc[HPR_ADC_MOTOR_LEFT] > HPR_OVERCURRENT_COUNTS) {
        faults |= HPR_F_OVERCURRENT_L;
        if (motor.duty_left) { motor.duty_left = 0; apply_motor(); }
    }
    if (s.adc[HPR_ADC_MOTOR_RIGHT] > HPR_OVERCURRENT_COUNTS) {
        faults |= HPR_F_OVERCURRENT_R;
        if (motor.duty_right) { motor.duty_right = 0; apply_motor(); }
    }
    s.relays = relays;
    s.faults = faults;
    s.cmd_seq = cmd_seq;
    s.rx_bad = rx_bad;
    send(HPR_T_SENSORS, out, hpr_pack_sensors(&s, out));
    /* Per-frame flags are reported once; the watchdog flag stays until the next MOTOR frame. */
    faults &= (uint16_t)~(HPR_F_BOOT | HPR_F_RX_ERROR | HPR_F_OVERCURRENT_L | HPR_F_OVERCURRENT_R |
                          HPR_F_LOOP_OVERRUN | HPR_F_RELAY_REFUSED);
}

void setup() {
    for (uint8_t i = 0; i < 4; i++) pinMode(RELAY_PINS[i], OUTPUT);
    apply_relays();
    pinMode(HPR_PIN_LEFT_PWM_A, OUTPUT);
    pinMode(HPR_PIN_LEFT_PWM_B, OUTPUT);
    pinMode(HPR_PIN_LEFT_EN, OUTPUT);
    pinMode(HPR_PIN_RIGHT_PWM_A, OUTPUT);
    pinMode(HPR_PIN_RIGHT_PWM_B, OUTPUT);
    pinMode(HPR_PIN_RIGHT_EN, OUTPUT);
    /* Timer2 (D9, D10) and Timer4 (D6, D7): prescaler 8 => 16 MHz / 8 / 510 = 3.92 kHz phase-correct PWM. */
    TCCR2B = (uint8_t)((TCCR2B & 0xF8) | 0x02);
    TCCR4B = (uint8_t)((TCCR4B & 0xF8) | 0x02);
    motors_off();
    pinMode(HPR_PIN_ENC_LEFT_A, INPUT_PULLUP);
    pinMode(HPR_PIN_ENC_LEFT_B, INPUT_PULLUP);
    pinMode(HPR_PIN_ENC_RIGHT_A, INPUT_PULLUP);
    pinMode(HPR_PIN_ENC_RIGHT_B, INPUT_PULLUP);
    enc_left_state = HPR_ENC_LEFT_STATE();
    enc_right_state = HPR_ENC_RIGHT_STATE();
    attachInterrupt(digitalPinToInterrupt(HPR_PIN_ENC_LEFT_A), isr_left, CHANGE);
    attachInterrupt(digitalPinToInterrupt(HPR_PIN_ENC_LEFT_B), isr_left, CHANGE);
    attachInterrupt(digitalPinToInterrupt(HPR_PIN_ENC_RIGHT_A), isr_right, CHANGE);
    attachInterrupt(digitalPinToInterrupt(HPR_PIN_ENC_RIGHT_B), isr_right, CHANGE);
    hpr_rx_init(&rx);
    Serial.begin(HPR_BAUD);
}

void loop() {
    uint32_t now = millis();
    while (Serial.available() > 0) {
        int n = hpr_rx_push(&rx, (uint8_t)Serial.read());
        if (n > 0) handle(rx.buf, (size_t)n, now);
    }
    if (relays != relay_target && now - relay_made_ms >= HPR_RELAY_SETTLE_MS) {   /* make settled: break */
        uint8_t refused;
        relays = hpr_relay_next(relays, relay_target, &refused);
        apply_relays();
    }
    if (rx.oversize) {
        rx_bad = (uint16_t)(rx_bad + rx.oversize < rx_bad ? 0xFFFF : rx_bad + rx.oversize);
        rx.oversize = 0;
        faults |= HPR_F_RX_ERROR;
    }
    if (!streaming) return;
    if (now - last_rx_ms > link_timeout_ms) {
        streaming = false;
        motors_off();
        return;
    }
    if (now - last_motor_ms > watchdog_ms) {
        faults |= HPR_F_WATCHDOG;
        if (motors_on) motors_off();
    }
    if ((int32_t)(now - next_sensor_ms) >= 0) {
        if (now - next_sensor_ms >= period_ms) {   /* missed a whole period: resynchronise */
            faults |= HPR_F_LOOP_OVERRUN;
            next_sensor_ms = now;
        }
        next_sensor_ms += period_ms;
        send_sensors(now);
    }
}
