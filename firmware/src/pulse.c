#include "pulse.h"

uint16_t pulse_motor_ticks(int16_t cmd_permille)
{
    if (cmd_permille > MOTOR_CMD_MAX_PERMILLE) {
        cmd_permille = MOTOR_CMD_MAX_PERMILLE;
    } else if (cmd_permille < -MOTOR_CMD_MAX_PERMILLE) {
        cmd_permille = -MOTOR_CMD_MAX_PERMILLE;
    }
    /* (1500 + cmd / 2) us * 2 ticks/us = 3000 + cmd ticks */
    return (uint16_t)((int16_t)MOTOR_NEUTRAL_TICKS + cmd_permille);
}

uint16_t pulse_servo_ticks(uint8_t angle_deg)
{
    if (angle_deg > SERVO_MAX_DEG) {
        angle_deg = SERVO_MAX_DEG;
    }
    /* 3000 ticks over 180 deg = 50/3 ticks per degree; +90 rounds to nearest. */
    uint16_t span = (uint16_t)(((uint32_t)angle_deg * (SERVO_MAX_TICKS - SERVO_MIN_TICKS) + SERVO_MAX_DEG / 2)
                               / SERVO_MAX_DEG);
    return (uint16_t)(SERVO_MIN_TICKS + span);
}

uint16_t pulse_echo_us(uint32_t rise_ticks, uint32_t fall_ticks)
{
    uint32_t us = (fall_ticks - rise_ticks) / PULSE_TICKS_PER_US;
    return us > 0xFFFFu ? 0xFFFFu : (uint16_t)us;
}
