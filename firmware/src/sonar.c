#include <avr/interrupt.h>
#include <util/atomic.h>
#include <util/delay.h>
#include "board.h"
#include "clock.h"
#include "pulse.h"
#include "sonar.h"

/* Trigger to end of the longest echo: 750 us hold-off + 18.5 ms, plus margin. */
#define PING_GIVE_UP_TICKS (22000UL * PULSE_TICKS_PER_US)

enum { IDLE, WAIT_RISE, WAIT_FALL, DONE };
static volatile uint8_t state = IDLE;
static volatile uint32_t rise_ticks, fall_ticks;
static uint32_t trigger_ticks;

void sonar_init(void)
{
    DDRB &= (uint8_t)~_BV(PING_BIT);
    PORTB &= (uint8_t)~_BV(PING_BIT);
    PCMSK0 = 0;
    PCICR |= _BV(PCIE0);
}

void sonar_trigger(void)
{
    PCMSK0 &= (uint8_t)~_BV(PCINT3);
    PORTB |= _BV(PING_BIT);
    DDRB |= _BV(PING_BIT);
    _delay_us(5);
    PORTB &= (uint8_t)~_BV(PING_BIT);
    DDRB &= (uint8_t)~_BV(PING_BIT);
    trigger_ticks = clock_ticks();
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        state = WAIT_RISE;
        PCIFR = _BV(PCIF0);
        PCMSK0 |= _BV(PCINT3);
    }
}

ISR(PCINT0_vect)
{
    uint32_t now = clock_ticks_isr();
    if (PINB & _BV(PING_BIT)) {
        if (state == WAIT_RISE) {
            rise_ticks = now;
            state = WAIT_FALL;
        }
    } else if (state == WAIT_FALL) {
        fall_ticks = now;
        state = DONE;
        PCMSK0 &= (uint8_t)~_BV(PCINT3);
    }
}

uint8_t sonar_poll(uint16_t *echo_us)
{
    uint8_t s;
    uint32_t rise, fall;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        s = state;
        rise = rise_ticks;
        fall = fall_ticks;
    }
    if (s == DONE) {
        uint16_t us = pulse_echo_us(rise, fall);
        *echo_us = us >= SONAR_NO_ECHO_US ? 0 : us;
        state = IDLE;
        return 1;
    }
    if (s != IDLE && clock_ticks() - trigger_ticks > PING_GIVE_UP_TICKS) {
        ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
            PCMSK0 &= (uint8_t)~_BV(PCINT3);
            state = IDLE;
        }
        *echo_us = 0;
        return 1;
    }
    return 0;
}
