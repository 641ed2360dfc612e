/* Arduino Uno pin map (../shared/HARDWARE.md) as ATmega328P ports. */
#ifndef ROVERD_BOARD_H
#define ROVERD_BOARD_H
#include <avr/io.h>

/* Encoders: right A on pin 2 (PD2, INT0) with B on pin 4 (PD4); left A on pin 3 (PD3, INT1) with B on 7 (PD7). */
#define ENC_R_A_BIT PD2
#define ENC_R_B_BIT PD4
#define ENC_L_A_BIT PD3
#define ENC_L_B_BIT PD7
/* Sabertooth S1 (left motor) on pin 5 (PD5), S2 (right motor) on pin 6 (PD6); pan servo on pin 9 (PB1). */
#define MOTOR_L_BIT PD5
#define MOTOR_R_BIT PD6
#define SERVO_BIT PB1
/* PING))) on pin 11 (PB3, PCINT3): trigger out, echo in. */
#define PING_BIT PB3

#define FW_MAJOR 1
#define FW_MINOR 0
#define FW_PATCH 0
#ifndef BUILD_ID
#define BUILD_ID 0UL
#endif

#endif
