#include <avr/interrupt.h>
#include <util/atomic.h>
#include "board.h"
#include "encoders.h"
#include "quad.h"

static volatile int32_t left_count, right_count;
/* previous state pre-shifted to (state << 2): the ISR then indexes the table with one OR */
static volatile uint8_t left_prev4, right_prev4;

/* Encoder state A << 1 | B straight from the PIND byte: one IN instruction, no digitalRead. */
#define R_STATE(p) ((uint8_t)((((p) >> (ENC_R_A_BIT - 1)) & 2u) | (((p) >> ENC_R_B_BIT) & 1u)))
#define L_STATE(p) ((uint8_t)((((p) >> (ENC_L_A_BIT - 1)) & 2u) | (((p) >> ENC_L_B_BIT) & 1u)))

void encoders_init(void)
{
    uint8_t in = _BV(ENC_R_A_BIT) | _BV(ENC_R_B_BIT) | _BV(ENC_L_A_BIT) | _BV(ENC_L_B_BIT);
    DDRD &= (uint8_t)~in;
    PORTD |= in; /* pull-ups: open-collector optical encoders */
    uint8_t p = PIND;
    right_prev4 = (uint8_t)(R_STATE(p) << 2);
    left_prev4 = (uint8_t)(L_STATE(p) << 2);
    EICRA = _BV(ISC00) | _BV(ISC10); /* any logical change on INT0 and INT1 */
    EIFR = _BV(INTF0) | _BV(INTF1);
    EIMSK = _BV(INT0) | _BV(INT1);
}

void encoders_read(int32_t *left_ticks, int32_t *right_ticks)
{
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        *left_ticks = left_count;
        *right_ticks = right_count;
    }
}

ISR(INT0_vect)
{
    uint8_t pins = PIND; /* one read: A and B from the same instant */
    uint8_t cur = R_STATE(pins);
    int8_t d = quad_step(right_prev4, cur);
    right_prev4 = (uint8_t)(cur << 2);
    if (d > 0) { /* ++/-- rather than += d: fewer registers to save in the ISR */
        right_count++;
    } else if (d < 0) {
        right_count--;
    }
}

ISR(INT1_vect)
{
    uint8_t pins = PIND; /* one read: A and B from the same instant */
    uint8_t cur = L_STATE(pins);
    int8_t d = quad_step(left_prev4, cur);
    left_prev4 = (uint8_t)(cur << 2);
    if (d > 0) { /* ++/-- rather than += d: fewer registers to save in the ISR */
        left_count++;
    } else if (d < 0) {
        left_count--;
    }
}
