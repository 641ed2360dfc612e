/* Quadrature decoding with the thesis lookup table, for an interrupt on channel A change only. */
#ifndef ROVERD_QUAD_H
#define ROVERD_QUAD_H
#include <stdint.h>

/* Count change indexed by (prev_state << 2 | cur_state), state = A << 1 | B, both sampled at A edges.
   Between two A edges B toggles once, so a real step changes both bits: 01<->10 is +1, 00<->11 is -1;
   anything else (a bounce, or a reversal with B unchanged) counts 0. */
extern const int8_t quad_table[16];

/* Encoder state from channel levels a, b (0 or 1). */
static inline uint8_t quad_state(uint8_t a, uint8_t b) { return (uint8_t)((a << 1) | b); }

/* Count change (-1, 0, +1) for a transition between two A-edge states: the thesis table alone. */
static inline int8_t quad_delta(uint8_t prev_state, uint8_t cur_state)
{
    return quad_table[((prev_state & 3u) << 2) | (cur_state & 3u)];
}

/* The table plus the step it drops. When A changed but B did not since the last A edge (the wheel reversed,
   or it started from rest with A moving first) the table says 0 and the count would slip by one at every
   reversal. The direction is then A xor B at this edge (forward: A rises with B low, falls with B high),
   which is also what the table returns on every transition it does count. */
/* always_inline: -Os would otherwise make it a call, and the call forces the ISR to save every register */
__attribute__((always_inline)) static inline int8_t quad_step(uint8_t prev4, uint8_t cur_state)
{
    int8_t d = quad_table[prev4 | cur_state];
    if (d == 0 && ((prev4 >> 3) ^ (cur_state >> 1)) & 1u) {
        d = (cur_state == 1u || cur_state == 2u) ? 1 : -1;
    }
    return d;
}

#endif
