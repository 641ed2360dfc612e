/* Timer1 (0.5 us ticks, 20 ms frame): the time base, the three R/C pulse outputs (pins 5, 6, 9) and the
   motor watchdog, which is enforced in the pulse interrupt itself so it holds even if the main loop hangs. */
#ifndef ROVERD_CLOCK_H
#define ROVERD_CLOCK_H
#include <stdint.h>

/* Start Timer1 and the pulse outputs: neutral motors (watchdog expired), servo at servo_ticks (0.5 us). */
void clock_init(uint16_t servo_ticks);

/* Free-running time in 0.5 us ticks (wraps after 2147 s); call with interrupts enabled. */
uint32_t clock_ticks(void);

/* Same, for use inside an ISR (interrupts already off). */
uint32_t clock_ticks_isr(void);

/* Milliseconds since boot. */
uint32_t clock_ms(void);

/* Motor pulse widths (0.5 us ticks) for pins 5 and 6, valid until deadline_ticks: every pulse that starts
   at or after the deadline is neutral (1500 us) until the next call. */
void motor_set(uint16_t left_ticks, uint16_t right_ticks, uint32_t deadline_ticks);

/* 1 once a pulse has started neutral because the motor deadline passed (cleared by motor_set). */
uint8_t motor_expired(void);

/* Servo pulse width (0.5 us ticks) for pin 9, from its next pulse on. */
void servo_set(uint16_t ticks);

#endif
