/* Wheel encoders: INT0/INT1 on channel A change, thesis lookup table, int32 totals. */
#ifndef ROVERD_ENCODERS_H
#define ROVERD_ENCODERS_H
#include <stdint.h>

/* Configure pins (pull-ups on), seed the previous states from the pins, enable INT0/INT1 on any change. */
void encoders_init(void);

/* Both totals, copied with interrupts off so neither is torn. */
void encoders_read(int32_t *left_ticks, int32_t *right_ticks);

#endif
