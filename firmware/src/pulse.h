/* R/C pulse maths. Widths are in Timer1 ticks of 0.5 us (16 MHz / 8), so 1500 + cmd/2 us is exact. */
#ifndef ROVERD_PULSE_H
#define ROVERD_PULSE_H
#include <stdint.h>

#define PULSE_TICKS_PER_US 2u
#define PULSE_PERIOD_TICKS 40000u     /* 20 ms frame */
#define MOTOR_NEUTRAL_TICKS 3000u     /* 1500 us: Sabertooth stop */
#define MOTOR_CMD_MAX_PERMILLE 1000
#define SERVO_MIN_TICKS 1500u         /* 750 us at 0 deg (right) */
#define SERVO_MAX_TICKS 4500u         /* 2250 us at 180 deg (left) */
#define SERVO_MAX_DEG 180u

/* Sabertooth pulse for a command in per mille (clamped to +-1000): 1500 us + cmd/2, in 0.5 us ticks. */
uint16_t pulse_motor_ticks(int16_t cmd_permille);

/* Servo pulse for an angle in degrees (clamped to 0..180): 750..2250 us linear, in 0.5 us ticks, rounded. */
uint16_t pulse_servo_ticks(uint8_t angle_deg);

/* Echo width in us from two 0.5 us tick timestamps (wrap-safe); saturates at 65535 us. */
uint16_t pulse_echo_us(uint32_t rise_ticks, uint32_t fall_ticks);

#endif
