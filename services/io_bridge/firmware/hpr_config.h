/*
 * hpr_config.h — firmware settings and pin map for the Arduino Mega 2560 (edit to match the wiring).
 * Every number says where it comes from; the host-side twin is [io_bridge] in deploy/robot.toml.
 */
#ifndef HPR_CONFIG_H
#define HPR_CONFIG_H

/* Firmware version; services/sim/emulated_devices.py FIRMWARE_VERSION mirrors it. */
#define HPR_FW_MAJOR 1
#define HPR_FW_MINOR 0
#define HPR_FW_PATCH 0

#define HPR_BAUD 115200UL            /* 46-byte SENSORS frames at 100 Hz use ~42 % of the line */

/* Defaults until the host's HELLO_REQ says otherwise. */
#define HPR_WATCHDOG_MS 200          /* no fresh MOTOR frame => motors to zero (safety stop) */
#define HPR_LINK_TIMEOUT_MS 1000     /* host silent => stop streaming, motors to zero */
#define HPR_SENSOR_PERIOD_MS 10      /* 100 Hz, controller period 0.01 s (thesis Table 1 / docs/models.md) */

/* Power-on relay pattern: S1 (primary battery) closed so the bus electronics are powered. */
#define HPR_DEFAULT_RELAYS 0x01

/* MegaMoto surge current 30 A (thesis Table 3) at 0.0745 V/A, 10-bit ADC at 5 V:
 * 30 * 0.0745 = 2.235 V -> 2.235 * 1024 / 5 = 457.7 counts; above 457 that side is cut until the
 * next MOTOR frame (cycle-by-cycle at the sensor rate). */
#define HPR_OVERCURRENT_COUNTS 457

/* Analog inputs A0..A11 in protocol order (PROTOCOL.md, SENSORS.adc):
 * battery1 V, battery1 I, battery2 V, battery2 I, supercap V, supercap I, fuel cell V, fuel cell I,
 * bus V, load I, left MegaMoto sense, right MegaMoto sense. */
#define HPR_ADC_MOTOR_LEFT 10
#define HPR_ADC_MOTOR_RIGHT 11

/* Relays S1..S4 (thesis §4.4, Fig. 43): HIGH closes the contact. */
#define HPR_PIN_RELAY_S1 30
#define HPR_PIN_RELAY_S2 31
#define HPR_PIN_RELAY_S3 32
#define HPR_PIN_RELAY_S4 33

/* MegaMoto H-bridges (one per motor, full-bridge mode): PWM on input A drives forward, on input B
 * reverse; EN high enables the bridge. Pins 9/10 are Timer2, 6/7 Timer4 (PWM set to 3.9 kHz below
 * the MegaMoto's 20 kHz limit, thesis Table 3). Set the boards' jumpers/wires to match. */
#define HPR_PIN_LEFT_PWM_A 9
#define HPR_PIN_LEFT_PWM_B 10
#define HPR_PIN_LEFT_EN 22
#define HPR_PIN_RIGHT_PWM_A 6
#define HPR_PIN_RIGHT_PWM_B 7
#define HPR_PIN_RIGHT_EN 23

/* Quadrature encoders (YUMO E6B2-CWZ3E, 1024 P/R, x4 decoding = 4096 counts/rev, thesis Table 1)
 * on external-interrupt pins; read through the port registers inside the ISRs:
 * D2 = PE4, D3 = PE5, D18 = PD3, D19 = PD2 (ATmega2560 pin mapping). */
#define HPR_PIN_ENC_LEFT_A 2
#define HPR_PIN_ENC_LEFT_B 3
#define HPR_PIN_ENC_RIGHT_A 18
#define HPR_PIN_ENC_RIGHT_B 19
#define HPR_ENC_LEFT_STATE() ((uint8_t)(((PINE >> 4) & 1) << 1 | ((PINE >> 5) & 1)))
#define HPR_ENC_RIGHT_STATE() ((uint8_t)(((PIND >> 3) & 1) << 1 | ((PIND >> 2) & 1)))

#endif
