/* Timer1 runs in CTC mode 4 at 2 MHz with TOP = 39999: one compare-A interrupt every 20 ms starts a pulse
   frame and advances the time base. Pins 5, 6 and 9 are not all OC1 pins, so their edges are software edges
   from compare-B: the interrupt is scheduled EDGE_WAKE_TICKS early and then spins on TCNT1 until the exact
   tick, so an encoder or UART interrupt that delays the entry by up to ~6 us does not change a pulse width.
   The three pulses run one after another in their own 2.5 ms slots, so no two edges are ever closer than
   500 us and each compare-B interrupt handles exactly one edge (about 8 us with interrupts off).
   Each pulse's width is latched at its own rising edge, so a change (or the watchdog) reaches every output
   at its next pulse, at most one 20 ms period later. */
#include <avr/interrupt.h>
#include <util/atomic.h>
#include "board.h"
#include "clock.h"
#include "pulse.h"

#define SLOT_TICKS 5000u      /* 2.5 ms per output: the longest pulse (2250 us) plus a gap */
#define FIRST_EDGE_TICKS 200u /* 100 us into the frame, well after the compare-A work */
#define EDGE_WAKE_TICKS 16u   /* wake 8 us before an edge */
#define N_EDGES 6u

/* One output edge: PORTx = (PORTx & x_and) | x_or. Rising and falling edges run the very same instructions,
   so the ISR's own delay cancels out of every pulse width. */
struct edge {
    uint16_t at; /* TCNT1 value */
    uint8_t d_and, d_or, b_and, b_or;
};

/* rise and fall of pin 5, of pin 6, of pin 9; the rise times are fixed, the fall times set at each rise */
static struct edge edges[N_EDGES] = {
    {FIRST_EDGE_TICKS, 0xFF, _BV(MOTOR_L_BIT), 0xFF, 0},
    {0, (uint8_t)~_BV(MOTOR_L_BIT), 0, 0xFF, 0},
    {FIRST_EDGE_TICKS + SLOT_TICKS, 0xFF, _BV(MOTOR_R_BIT), 0xFF, 0},
    {0, (uint8_t)~_BV(MOTOR_R_BIT), 0, 0xFF, 0},
    {FIRST_EDGE_TICKS + 2 * SLOT_TICKS, 0xFF, 0, 0xFF, _BV(SERVO_BIT)},
    {0, 0xFF, 0, (uint8_t)~_BV(SERVO_BIT), 0},
};
static uint8_t edge_next;

static volatile uint32_t base_ticks;
static volatile uint32_t base_ms;
static volatile uint16_t want_l = MOTOR_NEUTRAL_TICKS, want_r = MOTOR_NEUTRAL_TICKS, want_s;
static volatile uint32_t motor_deadline;
static volatile uint8_t expired = 1;

void clock_init(uint16_t servo_ticks)
{
    want_s = servo_ticks;
    DDRD |= _BV(MOTOR_L_BIT) | _BV(MOTOR_R_BIT);
    DDRB |= _BV(SERVO_BIT);
    PORTD &= (uint8_t)~(_BV(MOTOR_L_BIT) | _BV(MOTOR_R_BIT));
    PORTB &= (uint8_t)~_BV(SERVO_BIT);
    TCCR1A = 0;
    TCCR1B = _BV(WGM12) | _BV(CS11); /* CTC, TOP = OCR1A, clk/8 */
    OCR1A = PULSE_PERIOD_TICKS - 1u;
    TCNT1 = 0;
    TIFR1 = _BV(OCF1A) | _BV(OCF1B);
    TIMSK1 = _BV(OCIE1A);
}

uint32_t clock_ticks_isr(void)
{
    uint16_t t = TCNT1;
    uint32_t base = base_ticks;
    /* The counter wrapped but the compare-A interrupt that moves the base has not run yet. */
    if ((TIFR1 & _BV(OCF1A)) && t < PULSE_PERIOD_TICKS / 2u) {
        base += PULSE_PERIOD_TICKS;
    }
    return base + t;
}

uint32_t clock_ticks(void)
{
    uint32_t t;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { t = clock_ticks_isr(); }
    return t;
}

uint32_t clock_ms(void)
{
    uint16_t t;
    uint32_t ms;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        t = TCNT1;
        ms = base_ms;
        if ((TIFR1 & _BV(OCF1A)) && t < PULSE_PERIOD_TICKS / 2u) {
            ms += PULSE_PERIOD_TICKS / 2000u;
            t = 0;
        }
    }
    return ms + t / 2000u;
}

void motor_set(uint16_t left_ticks, uint16_t right_ticks, uint32_t deadline_ticks)
{
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        want_l = left_ticks;
        want_r = right_ticks;
        motor_deadline = deadline_ticks;
        expired = 0;
    }
}

uint8_t motor_expired(void)
{
    return expired;
}

void servo_set(uint16_t ticks)
{
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { want_s = ticks; }
}

ISR(TIMER1_COMPA_vect)
{
    base_ticks += PULSE_PERIOD_TICKS;
    base_ms += PULSE_PERIOD_TICKS / 2000u;
    edge_next = 0;
    OCR1B = FIRST_EDGE_TICKS - EDGE_WAKE_TICKS;
    TIFR1 = _BV(OCF1B);
    TIMSK1 |= _BV(OCIE1B);
}

/* Width of the motor pulse starting now at tick `at` of this frame: neutral once the deadline has passed.
   Expiry is latched into the wanted widths, so the 32-bit comparison wrapping after 1073 s cannot revive an
   old command. */
static uint16_t motor_width(uint16_t at, volatile uint16_t *want)
{
    if (!expired && (int32_t)(base_ticks + at - motor_deadline) >= 0) {
        expired = 1;
        want_l = MOTOR_NEUTRAL_TICKS;
        want_r = MOTOR_NEUTRAL_TICKS;
    }
    return *want;
}

ISR(TIMER1_COMPB_vect)
{
    uint8_t i = edge_next;
    struct edge *e = &edges[i];
    uint16_t at = e->at;
    while ((int16_t)(TCNT1 - at) < 0) {
    }
    PORTD = (uint8_t)((PORTD & e->d_and) | e->d_or);
    PORTB = (uint8_t)((PORTB & e->b_and) | e->b_or);
    /* after a rise: set this pulse's fall from the width wanted right now */
    if (i == 0) {
        edges[1].at = at + motor_width(at, &want_l);
    } else if (i == 2) {
        edges[3].at = at + motor_width(at, &want_r);
    } else if (i == 4) {
        edges[5].at = at + want_s;
    }
    if (++i >= N_EDGES) {
        TIMSK1 &= (uint8_t)~_BV(OCIE1B);
    } else {
        OCR1B = edges[i].at - EDGE_WAKE_TICKS;
    }
    edge_next = i;
}
